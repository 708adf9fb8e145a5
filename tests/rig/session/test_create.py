"""A session's provenance (rig.session.create): the package's version and the source tree's
commit are looked up once per process, not once per session."""

from __future__ import annotations

import subprocess

import pytest

from rig.session import create as C


def test_the_commit_is_asked_of_git_once_per_process(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[list[str]] = []

    def run(args, *a, **kw):  # git, as a checkout at commit "abc1" answers (no subprocess)
        calls.append(list(args))
        return subprocess.CompletedProcess(args, 0, "abc1\n", "")

    monkeypatch.setattr(C.subprocess, "run", run)
    C.git_commit.cache_clear()
    try:
        assert C.git_commit() == "abc1" and C.git_commit() == "abc1"
        assert C.package_version() == C.package_version()
        assert [c[-2:] for c in calls] == [["rev-parse", "HEAD"]]
    finally:
        C.git_commit.cache_clear()
