"""The suite's own scheduling (tests/conftest.py): a worker that yielded the CPU to the real-time
group takes its share back once that group is done."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

PROBE = """
import os, sys
from pathlib import Path
import tests.conftest as c
def nice(): return os.getpriority(os.PRIO_PROCESS, 0)
c._nice_cpu_worker()
niced = nice()
c._unnice_cpu_worker()  # no flag yet: the caller decides; this is the call it makes once set
print(niced, nice(), Path('/proc/self/autogroup').read_text().split()[-1])
"""


@pytest.mark.skipif(
    os.geteuid() != 0, reason="lowering a nice takes CAP_SYS_NICE; this user stays niced"
)
def test_a_niced_worker_returns_to_nice_0() -> None:
    out = subprocess.run(
        [sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    assert out == ["15", "0", "0"]


def test_the_real_time_group_marks_itself_done_in_a_private_directory(tmp_path: Path) -> None:
    """The flag directory the controller makes is private, and the flag is what workers read."""
    import tests.conftest as c

    env = os.environ.get(c._FLAGS_ENV)
    try:
        os.environ[c._FLAGS_ENV] = str(tmp_path)
        assert not c._realtime_done()
        (tmp_path / c._REALTIME_DONE).touch()
        assert c._realtime_done()
    finally:
        if env is None:
            os.environ.pop(c._FLAGS_ENV, None)
        else:
            os.environ[c._FLAGS_ENV] = env
    flags = os.environ.get(c._FLAGS_ENV)
    assert flags and (os.stat(flags).st_mode & 0o077) == 0


def test_the_model_was_compiled_once_before_the_first_test() -> None:
    """The controller's warm-up ended, and well (its exit code in the flag): a warm-up that broke
    would otherwise go unseen, every process compiling the kernel on its own again."""
    import tests.conftest as c

    flag = Path(os.environ[c._FLAGS_ENV]) / c._MODEL_WARM
    assert flag.read_text() == "0\n"


def test_a_test_waits_for_the_warm_up_flag(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    import tests.conftest as c

    monkeypatch.setenv(c._FLAGS_ENV, str(tmp_path))
    flag = tmp_path / c._MODEL_WARM
    timer = threading.Timer(0.3, flag.write_text, ("0\n",))
    timer.start()
    c._wait_model_warm.__wrapped__()  # (the cached one has returned already in this process)
    assert flag.exists()  # it returned once the flag was there, not before
    timer.join()


class _Config:
    def __init__(self, markexpr: str) -> None:
        self.markexpr = markexpr

    def getoption(self, name: str, default: object = None) -> object:
        return self.markexpr if name == "markexpr" else default


def test_the_fast_lane_leaves_out_only_the_modules_that_are_system_throughout() -> None:
    import tests.conftest as c

    fast = _Config("not system")
    assert c.pytest_ignore_collect(c.TESTS / "rig/run/test_soak.py", fast) is True
    assert c.pytest_ignore_collect(c.TESTS / "rig/cli", fast) is True  # a folder of SYSTEM_MODULES
    # a module with system tests and fast ones, a helper module, and other lanes: collected
    assert c.pytest_ignore_collect(c.TESTS / "rig/run/test_runner.py", fast) is None
    assert c.pytest_ignore_collect(c.TESTS / "rig/catalog/helpers.py", fast) is None
    for expr in ("", "system", "not system and not slow"):
        assert c.pytest_ignore_collect(c.TESTS / "rig/run/test_soak.py", _Config(expr)) is None


def test_the_queue_hands_out_realtime_system_then_the_longest_fast_modules_first() -> None:
    import tests.conftest as c

    q = c._RealtimeFirst()
    for scope in (
        "fast:model/test_params.py",
        f"fast:{c.FAST_FIRST[1]}",
        "system:rig/session/test_files.py",
        f"fast:{c.FAST_FIRST[0]}",
        c.REALTIME,
        "fast:drivers/core/test_clock.py",
    ):
        q[scope] = {}
    order = [q.popitem(last=False)[0] for _ in range(len(q))]
    assert order == [
        c.REALTIME,
        "system:rig/session/test_files.py",
        f"fast:{c.FAST_FIRST[0]}",
        f"fast:{c.FAST_FIRST[1]}",
        "fast:model/test_params.py",  # the rest as xdist queued them
        "fast:drivers/core/test_clock.py",
    ]


def test_can_is_imported_without_its_asammdf_and_asammdf_still_imports() -> None:
    """python-can's own MF4 log I/O is held out (its import of asammdf was most of `import can`
    in each worker); asammdf, which the rig's MDF4 export imports itself, imports as before."""
    import can.io.mf4

    assert can.io.mf4.asammdf is None
    import asammdf

    assert asammdf.MDF is not None
