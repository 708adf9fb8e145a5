"""The suspenders, one class per rule (rig/run/suspenders.py): each rule on exactly when its
fields of the suspend block say so, and a new rule is one class listed in RULES (the conditions
and `rig check` pick it up with no other edit)."""

from __future__ import annotations

import numpy as np
import pytest

from drivers.bench.rigfile import load_rig
from drivers.bench.riglike import RigEvent
from drivers.core.blocks import Block
from rig.protocol import load as P
from rig.run import suspend as SP
from rig.run import suspenders as R
from rig.protocol.limits import effective_limits
from rig.protocol.suspend_schema import Suspend

from tests.rig.run.test_suspend import text


def _conditions(cfg: Suspend) -> SP.Conditions:
    plan = P.parse(text(), "t.yaml")
    config = load_rig(None)[0]
    return SP.Conditions(cfg, effective_limits(plan, config), config)


@pytest.mark.parametrize(
    "fields, kinds",
    [
        ({"sensor_silent": False, "emcy": False}, set()),
        ({"sensor_silent": False, "emcy": True}, {"emcy"}),
        ({"emcy": False}, {"sensor_silent"}),
        ({"sensor_silent": False, "emcy": False, "residual_windows": 2}, {"residual"}),
        ({"sensor_silent": False, "emcy": False, "p_acc_tolerance_pct": 5.0}, {"p_acc"}),
        ({"sensor_silent": False, "emcy": False, "p_acc_max_mpa": 0.5}, {"p_acc"}),
    ],
)
def test_each_rule_is_on_exactly_when_its_fields_say(fields, kinds):
    c = _conditions(Suspend(**fields))
    assert {type(r).kind for r in c.rules} == kinds


def test_the_emcy_rule_suspends_on_a_warning_only():
    c = _conditions(Suspend(sensor_silent=False))
    c.rig_event(RigEvent("emcy", "p_h: 0x5000", 1.0, "flag"))
    assert c.first() is None
    c.rig_event(RigEvent("emcy", "p_h: 0x5000", 1.5, "warn"))
    got = c.first()
    assert got is not None and got[0] == "emcy" and got[1].since == 1.5


def test_a_new_rule_is_one_class(monkeypatch):
    """A rule added to RULES alone suspends (through Conditions) and is described by
    `rig check`: no edit of the conditions, the control or the runner."""

    class CoilHot:
        kind = "coil_hot"

        def __init__(self, cfg, limits, config) -> None:
            pass

        @staticmethod
        def enabled(cfg):
            return True

        @staticmethod
        def describe(cfg, sensor_timeout_s):
            return ["the coil hot"]

        def observe(self, seen, board):
            if isinstance(seen, R.Measured):
                for b in seen.blocks:
                    if b.channel == "i_coil" and (np.abs(b.value) > 5.0).any():
                        board.set(self.kind, True, "coil current over 5 A", float(b.t_s[0]))

    monkeypatch.setattr(SP, "RULES", (*R.RULES, CoilHot))
    monkeypatch.setattr(R, "RULES", (*R.RULES, CoilHot))
    cfg = Suspend(sensor_silent=False, emcy=False)
    c = _conditions(cfg)
    t = np.array([2.0, 2.001])
    c.blocks([Block("i_coil", t, np.array([1.0, 1.0]), np.ones(2, bool), "A")], None)
    assert c.first() is None
    c.blocks([Block("i_coil", t + 1, np.array([6.0, 1.0]), np.ones(2, bool), "A")], None)
    got = c.first()
    assert got is not None and got[0] == "coil_hot" and got[1].since == 3.0
    assert "the coil hot" in R.describe(cfg, 1.0)[0]
