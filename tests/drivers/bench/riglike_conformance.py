"""Checked by a type checker (tests/drivers/bench/test_riglike.py runs mypy on this file): both rigs
are RigLike, so a member the runner uses cannot exist on one side only."""

from __future__ import annotations

from drivers.bench.rig import Rig
from drivers.bench.riglike import RigLike
from drivers.bench.fake import FakeRig


def real(rig: Rig) -> RigLike:
    return rig


def fake(rig: FakeRig) -> RigLike:
    return rig
