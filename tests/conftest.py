"""The two lanes of the suite: `system` marks the tests that run the simulated rig; and the
groups the suite runs in side by side (`pytest -n 3`, pyproject.toml's addopts).

A test is `system` when it runs a real or simulated bus, socket or pseudo-terminal, a `rig`
subprocess, the Runner on the simulated Rig, the model twin's process, or renders a report; the
rest is the fast lane (`pytest -m "not system"`, under a minute): every physics function, the
protocol parser, the session writer and reader on the fake rig, the drivers' codecs against
recorded exchanges. The marker is set here from the tables below (by what each test does, and its
measured duration), never by hand in the test files, so a test moved between files keeps its lane
by a one-line change here. `pytest -q` runs both lanes.

The groups (pytest-xdist's `--dist loadgroup` with the scheduler below, three workers):
`realtime`, the system tests that run the simulated rig against a clock (paced or wall: the rig,
its instruments and the twin on real time), one after another on one worker that runs nothing
else until they are done; everything else (the fast lane, and the system tests whose rig, if
any, runs --fast: fits, reports, the model's compiles, the CI soak) grouped by module (a
module's fixtures are made once) on the other two, each at nice 15 in a session of its own (see
`_nice_cpu_worker`), so that a real-time test's processes have the CPU first, and back at nice 0
once the real-time group is done (`_unnice_cpu_worker`). The heaviest
groups go first (see `_RealtimeFirst`). Without xdist (or with -n 0 / 1) they run one after the
other.

Before any test the controller has one process compile the model's kernel into the disk cache (or
find it there), and every test waits for it (`_start_model_warm_up`): on a cold cache every worker
and `rig` process compiled it at once. The fast lane (`-m "not system"`) does not even import the
modules that are system throughout (`pytest_ignore_collect`).
"""

from __future__ import annotations

import ast
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Iterator
from functools import cache
from pathlib import Path

import pytest

from drivers.core.pycan import import_python_can

TESTS = Path(__file__).resolve().parent

# The bytecode of what the suite imports after this (the test modules as pytest rewrites their
# asserts, and rig, drivers, model) is cached in __pycache__/ (ignored by git) even where
# PYTHONDONTWRITEBYTECODE is set, as it is on the shared machine: every worker re-rewrote and
# re-compiled ~75 000 lines at each start otherwise, 3.1 of the 7.1 CPU s a worker took to
# collect the fast lane there (issue 29).
sys.dont_write_bytecode = False


# python-can in each worker without its import of asammdf (drivers/core/pycan.py: ~1 of the 1.5
# CPU s `import can` took in each worker; issue 29)
import_python_can()
# numba's third-party extensions (awkward and sparse here, with pyarrow and pandas) not loaded
# by the workers and what they start, as the `rig` command does for itself (model._jit)
os.environ.setdefault("RIG_NUMBA_EXTENSIONS", "off")

#: Whole folders and modules (paths relative to tests/) in the system lane.
SYSTEM_MODULES: frozenset[str] = frozenset(
    {
        "rig/cli/",  # `rig` subprocesses and full runs on the simulated rig
        "drivers/bench/test_rig.py",  # the assembled simulated Rig, its process and ptys
        "drivers/canopen/test_hub.py",  # the simulated bus served as socketcand on 127.0.0.1
        "drivers/canopen/test_master_socketcand.py",  # the bulk client on local sockets, a served hub
        "drivers/flowmeter/test_sim.py",  # the simulated meter on a pty (raw frames, pymodbus)
        "drivers/siggen/test_sim.py",  # the simulated generator over TCP, a VISA client
        "drivers/siggen/test_known_state.py",  # a VISA client, then the driver, over TCP; plant
        "model/test_compile.py",  # compiles the model in fresh interpreters
        "test_import_contracts.py",  # lint-imports subprocesses on a copy of the packages
        "rig/live/test_stream.py",  # the rerun stream and its process
        "rig/live/test_twin.py",  # the model twin's process beside the simulated rig
        "rig/live/test_residuals.py",  # runs with the twin, residual trips
        "rig/live/test_residuals_en.py",  # runs with the twin, the interlock on E_n
        "rig/offline/test_report.py",  # renders the report (headless Chromium)
        "rig/offline/test_report_render.py",  # matplotlib figures drawn (seconds)
        "rig/offline/test_report_figures.py",  # a matplotlib figure drawn (a second)
        "rig/offline/test_export.py",  # runs a session, then `rig export` (and readers)
        "rig/offline/test_fit.py",  # sessions recorded on the simulated rig, fitted
        "rig/offline/test_trend.py",  # several sessions run by the Runner
        "rig/offline/test_executor.py",  # local worker processes and a dask cluster
        "rig/run/test_commissioning_sim.py",  # the commissioning checks on the simulated rig
        "rig/run/test_fault_schedule.py",  # `rig run` with scheduled faults
        "rig/run/test_soak.py",  # 310 steps on the simulated rig (--fast), RSS sampled
        "rig/run/test_en_sweep.py",  # sweep_200Hz's 36 steps on the model plant twice: ~20 s CPU
        "rig/run/test_suspend_sim.py",  # suspend and resume, `rig pause` on the simulated rig
        "rig/run/test_hangup.py",  # the key reader on a pseudo-terminal whose master closes
        "rig/session/test_disk.py",  # a run that fills a small file system
        "rig/catalog/",  # Tiled servers on 127.0.0.1 (and PostgreSQL), `rig run --catalog`
        "drivers/core/test_pycan.py",  # what a fresh interpreter imports (subprocesses)
        "rig/session/test_pandas_lazy.py",  # what a fresh interpreter imports (subprocesses)
    }
)

#: Single tests (tests/-relative module path :: function name) in the system lane, from modules
#: that are otherwise fast.
SYSTEM_TESTS: frozenset[str] = frozenset(
    {
        "drivers/canopen/test_master_on_hub.py::test_real_bus_kwargs_and_a_bus_that_cannot_open",
        "drivers/canopen/test_master_on_hub.py::test_sync_timer_and_timebase_by_interface",
        "drivers/canopen/test_master_on_hub.py::test_listener_sees_sync_from_another_bus_only",
        "drivers/bench/test_riglike.py::test_instances_conform",  # opens the simulated Rig
        # what a fresh interpreter imports as it loads the model (subprocesses)
        "model/test_numba_extensions.py::test_off_loads_no_extension_and_the_model_computes_the_same",
        # U_model's background process (a spawn, no rig)
        "rig/run/test_model_u.py::test_the_background_process_gives_the_same_numbers_and_ends_when_stopped",
        # the SYNC producer against the wall clock (real-time timing)
        "drivers/canopen/test_master.py::test_sync_real_time_never_waits_and_does_not_drift",
        "drivers/canopen/test_master.py::test_sync_catches_up_after_a_stall_without_skipping_or_bursting",
        "drivers/canopen/test_master.py::test_sync_skips_slots_after_a_long_stall",
        "drivers/canopen/test_master.py::test_sync_periodic_timer_uses_python_can_send_periodic",
        "drivers/canopen/test_master_on_hub.py::test_real_time_on_the_bus_order_every_sample_at_its_sync_time",
        "drivers/canopen/test_master_on_hub.py::test_adapter_clock_stamps_mapped_by_the_estimated_offset",
        # a simulated node's 1 ms event timer against its 10 ms inhibit time, on the wall clock:
        # on a worker at nice 15 (the fast lane's, while the real-time group runs) its timer
        # thread woke late and the median gap was 15.2 ms (fresh-clone CI of 6a810d2); it
        # passes beside two spinners at nice 0
        "drivers/canopen/test_cia301.py::test_event_timer_and_inhibit",
        # the driver against the simulated meter or generator on a pty or a socket
        "drivers/flowmeter/test_driver.py::test_sim_sitrans_preset_end_to_end",
        "drivers/flowmeter/test_driver.py::test_legacy_rig_settings_agree_between_driver_and_sim",
        "drivers/flowmeter/test_driver.py::test_rig_file_map_against_the_simulated_promass",
        "drivers/flowmeter/test_driver.py::test_sim_repeated_connects_write_the_scan_list_once",
        "drivers/siggen/test_driver.py::test_siggen_sim_settings_conflict_raises_and_leaves_state",
        "drivers/siggen/test_driver.py::test_siggen_over_tcp_socket_url",
        "drivers/simkit/test_plant.py::test_real_time_thread_keeps_ahead_of_the_wall_clock",
        "drivers/simkit/test_plant.py::test_real_time_thread_is_not_niced_below_the_instruments",
        # real-time gaps of a threaded simulated node (40 ms EMCY repeats within 30-70 ms): flaked under load
        "drivers/canopen/test_products.py::test_jumo_status_and_emcy_repeat",
        "drivers/canopen/test_master_on_hub.py::test_emcy_flags_a_channel_until_the_error_reset",
        # the master's 1 s wall reply timeout against a silent node: failed in the fast lane at
        # load 6-8 (3 of 3 full runs there), passed alone; real time, so the realtime group
        "drivers/canopen/test_master_on_hub.py::test_silent_node_is_reported_and_does_not_stall_the_virtual_clock",
        # the master on the simulated bus for 1.0 s / 0.6 s of wall time, counting what arrived
        # (500 identical frames; over 100 samples): failed in the fast lane at load 5-9, three
        # of about ten runs on 2026-12-25 (one alone at load 5); real time, so the realtime group
        "drivers/canopen/test_master_on_hub.py::test_stuck_value_and_bad_frames_are_flagged",
        "drivers/canopen/test_master_on_hub.py::test_factory_default_products_commissioned_and_every_channel_on_the_sync",
        # the same for 0.3 s of wall time (over 50 samples a channel): failed in the fast lane
        # at load 10 (1 of 4 runs on 2026-12-25, -n 2)
        "drivers/canopen/test_master_on_hub.py::test_sync_counter_written_to_every_node",
        "drivers/bench/test_riglike.py::test_a_type_checker_agrees",  # mypy in a subprocess
        "drivers/amplifier/test_sim.py::test_interlock_framing_over_the_pty_with_hand_made_frames",
        "rig/run/test_interlock.py::test_interlock_trip_on_the_simulated_amplifier",  # the Rig, --fast
        "rig/run/test_interlock.py::test_rig_run_rehearses_the_interlock_reset",  # `rig run --fast`
        "rig/run/test_interlock.py::test_a_latched_interlock_does_not_refuse_connect_and_the_run_asks",
        # the simulated Rig (--fast) opened, its commissioning probe (and the Runner) on it
        "rig/run/test_interlock.py::test_an_interlock_opened_in_the_probe_is_the_trip_not_a_sensor_verdict",
        # the calibration rule on `rig check` and on `rig run` over the FakeRig: no clock
        "rig/cli/test_calibration.py::test_rig_check_refuses_one_line_per_channel",
        "rig/cli/test_calibration.py::test_rig_check_allows_and_says_so",
        "rig/cli/test_calibration.py::test_in_force_on_the_due_date",
        "rig/cli/test_calibration.py::test_rig_run_refuses_before_anything_connects",
        "rig/cli/test_calibration.py::test_allowed_run_records_the_flag_the_event_the_calibrations_and_budgets",
        "rig/cli/test_calibration.py::test_a_run_in_force_records_the_flag_false",
        "drivers/canopen/test_echo.py::test_virtual_bus_receives_the_sync_echo",
        "drivers/canopen/test_echo.py::test_socketcand_auto_receives_the_sync_echo_and_own_would_not",
        "drivers/amplifier/test_driver.py::test_sim_both_interlock_readings_refuse_an_open_loop",
        "drivers/amplifier/test_driver.py::test_sim_a_wrong_reading_still_leaves_the_output_off",
        "rig/protocol/test_load.py::test_cli_subprocess_exit_code",
        "rig/run/test_runner.py::test_trip_on_the_simulated_rig_puts_it_in_the_safe_state",
        "rig/run/test_runner.py::test_prompts_on_the_simulated_rig_set_the_plant",
        "rig/run/test_runner.py::test_a_ramp_longer_than_its_settle_delays_the_measurement",  # 10 s
        "rig/run/test_shipped_sweeps.py::test_bias_sweep_follows_the_model_and_peaks_at_2_25_to_2_5_V",
        "rig/run/test_settle.py::test_auto_on_the_simulated_rig_settles_between_its_bounds_with_the_fixed_settles_flow",
        "rig/run/test_shipped_sweeps.py::test_accumulator_sweep_follows_the_model_and_falls_with_the_pre_charge",
        "rig/session/test_store.py::test_kill_9_leaves_a_readable_file",
        "rig/session/test_store.py::test_kill_9_while_creating_leaves_no_broken_session",
        "rig/session/test_files.py::test_h5dump_and_h5ls_read_a_real_session",
        "rig/session/test_files.py::test_recover_clears_the_flag_of_a_session_killed_with_sigkill",
        "rig/session/test_files.py::test_recover_moves_a_recorded_end_left_behind_the_chunks_on",
        "rig/session/test_files.py::test_rig_sessions_recovers_crashed_sessions_and_says_so",
        "rig/session/test_files.py::test_rig_sessions_removes_what_killed_writers_left",
        "rig/session/test_files.py::test_untrusted_files_give_one_line_and_exit_2",
    }
)


#: System-lane modules and tests that do not run the simulated rig against a clock (their rig, if
#: any, runs --fast): CPU-bound, they run on the other workers beside the real-time tests.
NOT_REAL_TIME: frozenset[str] = frozenset(
    {
        "model/test_compile.py",
        "test_import_contracts.py",
        "rig/cli/test_model.py",  # the model's commands, no rig
        "rig/cli/test_bad_input.py",  # refusals before anything connects, and --fast runs
        "rig/cli/test_calibration.py",  # the calibration rule over the FakeRig: no clock
        "rig/cli/test_run.py::test_unknown_key_in_protocol",  # refused before any rig
        "rig/cli/test_run.py::test_bad_value_in_protocol",  # refused before any rig
        "rig/cli/test_run.py::test_missing_protocol",  # refused before any rig
        "rig/cli/test_run.py::test_fast_on_a_real_rig_is_refused",  # refused before any rig
        "rig/cli/test_run.py::test_protocol_rig_file_is_used_and_checked",  # refused before any rig
        "rig/cli/test_run.py::test_bad_rig_file",  # refused before any rig
        "rig/cli/test_run.py::test_protocol_beyond_the_rigs_hard_limits",  # refused before any rig
        "rig/cli/test_run.py::test_registered_on_the_rig_group",
        "rig/offline/",
        "rig/session/test_files.py",  # h5dump, recovery of killed writers: no rig
        "rig/session/test_store.py",
        "rig/catalog/",  # Tiled servers and PostgreSQL, runs --fast
        "rig/run/test_soak.py",
        "rig/run/test_en_sweep.py",  # the model only, no rig
        "rig/run/test_hangup.py",  # a pty, no rig
        "rig/run/test_model_u.py",  # U_model's background process, no rig
        "drivers/core/test_pycan.py",  # fresh interpreters, no rig
        "model/test_numba_extensions.py",  # fresh interpreters, no rig
        "rig/session/test_pandas_lazy.py",  # a fresh interpreter, no rig
        "drivers/bench/test_riglike.py::test_a_type_checker_agrees",
        "rig/run/test_interlock.py::test_interlock_trip_on_the_simulated_amplifier",  # --fast
        "rig/run/test_interlock.py::test_rig_run_rehearses_the_interlock_reset",  # --fast
        "rig/run/test_interlock.py::test_a_latched_interlock_does_not_refuse_connect_and_the_run_asks",
        "rig/run/test_interlock.py::test_an_interlock_opened_in_the_probe_is_the_trip_not_a_sensor_verdict",
    }
)

#: nice of the workers beside the real-time one (a real-time test's processes run at nice 0, its
#: stream at 5)
CPU_GROUP_NICE = 15

#: Fixtures that put the simulated instrument on a pty against its driver, or run the real plant:
#: every test that requests one is in the system lane (tests/drivers/test_*.py, "-- against the
#: simulator over a pty" halves).
SYSTEM_FIXTURES: frozenset[str] = frozenset({"sim_amp", "sim_meter", "sim_gen", "real_plant"})


@cache
def _test_names(module: Path) -> frozenset[str]:
    """The test functions and methods defined in a test module."""
    tree = ast.parse(module.read_text(encoding="utf-8"))
    return frozenset(
        n.name for n in ast.walk(tree) if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef)
    )


def _check_tables() -> None:
    """Every entry names a file (or folder) and a test that exist: a test renamed or moved must
    not fall silently into the fast lane's other side."""
    stale = [
        m
        for m in SYSTEM_MODULES | NOT_REAL_TIME | set(FAST_FIRST)
        if "::" not in m and not (TESTS / m).exists()
    ]
    for entry in SYSTEM_TESTS | {e for e in NOT_REAL_TIME if "::" in e}:
        module, name = entry.split("::")
        if not (TESTS / module).is_file() or name not in _test_names(TESTS / module):
            stale.append(entry)
    if stale:
        raise pytest.UsageError(
            "tests/conftest.py names tests that do not exist: " + ", ".join(sorted(stale))
        )


def is_system(module: str, name: str, fixtures: frozenset[str] = frozenset()) -> bool:
    """module: the test file relative to tests/ (posix); name: the test function's name;
    fixtures: the fixtures it requests."""
    return (
        f"{module}::{name}" in SYSTEM_TESTS
        or bool(fixtures & SYSTEM_FIXTURES)
        or _listed(SYSTEM_MODULES, module, name)
    )


def pytest_ignore_collect(collection_path: Path, config: pytest.Config) -> bool | None:
    """The fast lane (`-m "not system"`, exactly) does not import the modules whose every test is
    in the system lane (SYSTEM_MODULES): it would deselect all of them anyway, and importing them
    in each worker (Tiled, Dask, rerun, the catalog's servers) was a good part of its start."""
    if config.getoption("markexpr", "") != "not system":
        return None
    try:
        rel = collection_path.resolve().relative_to(TESTS).as_posix()
    except ValueError:
        return None
    if collection_path.is_dir():
        rel += "/"
    elif not rel.endswith(".py") or not Path(rel).name.startswith("test_"):
        return None
    return any(rel == m or (m.endswith("/") and rel.startswith(m)) for m in SYSTEM_MODULES) or None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if os.environ.get("PYTEST_XDIST_WORKER", "gw0") == "gw0":  # one worker checks for all
        _check_tables()
    for item in items:
        try:
            module = item.path.resolve().relative_to(TESTS).as_posix()
        except ValueError:  # not under tests/
            continue
        if isinstance(item, pytest.Function):
            name, fixtures = item.originalname, frozenset(item.fixturenames)
        else:
            name, fixtures = item.name, frozenset()
        system = is_system(module, name, fixtures)
        if system:
            item.add_marker(pytest.mark.system)
        real_time = system and not _listed(NOT_REAL_TIME, module, name)
        item.add_marker(pytest.mark.xdist_group(_group(module, system, real_time)))


def _listed(table: frozenset[str], module: str, name: str) -> bool:
    return f"{module}::{name}" in table or any(
        module == m or (m.endswith("/") and module.startswith(m)) for m in table
    )


def _group(module: str, system: bool, real_time: bool) -> str:
    """The xdist group of a test: `realtime`, or its module with its lane (the scheduler's
    order)."""
    if real_time:
        return REALTIME
    return f"{'system' if system else 'fast'}:{module}"


#: the group of the real-time tests (one worker, one after another)
REALTIME = "realtime"


class _RealtimeFirst(OrderedDict[str, dict[str, bool]]):
    """xdist's queue of work units (scopes = groups here), popped in this order: the real-time
    group first (so that the first worker gets it, and nothing more until it is almost done:
    xdist gives a worker more once it has two tests or fewer pending), then the system modules,
    then the fast lane's (FAST_FIRST first), each in xdist's order (most tests first). xdist pops
    with popitem(last=False)."""

    def popitem(self, last: bool = True) -> tuple[str, dict[str, bool]]:
        if last:
            return super().popitem(last=True)
        key = min(self, key=_rank)  # min keeps the first of equal ranks
        return key, self.pop(key)


#: The fast lane's longest modules, longest first (wall s at `-n 0`, 2026-12-25 09:00, load 3-4:
#: 9.3, 9.1, 5.9, 5.2, 3.7, 3.7, 2.9, 2.4, 2.2, 2.0, 1.9): their groups go out before the rest,
#: which xdist orders by test count, so that no long one starts last and runs alone at the end.
FAST_FIRST: tuple[str, ...] = (
    "rig/run/test_stroke.py",
    "rig/run/test_runner.py",
    "rig/run/test_suspend.py",
    "rig/protocol/test_load.py",
    "drivers/canopen/test_cia301.py",
    "drivers/canopen/test_master_on_hub.py",
    "rig/run/test_coverage.py",
    "drivers/canopen/test_sensors.py",
    "drivers/test_import_paths.py",
    "test_reexports.py",
    "drivers/canopen/test_products.py",
)


def _rank(scope: str) -> tuple[int, int]:
    if scope == REALTIME:
        return (0, 0)
    if scope.startswith("system:"):
        return (1, 0)
    module = scope.removeprefix("fast:")
    return (2, FAST_FIRST.index(module)) if module in FAST_FIRST else (3, 0)


def pytest_xdist_make_scheduler(config: pytest.Config, log: object) -> object | None:
    """`--dist loadgroup` with the queue above (xdist's documented hook; None: its own)."""
    if config.getoption("dist", None) != "loadgroup":
        return None
    from xdist.scheduler import LoadGroupScheduling

    scheduler = LoadGroupScheduling(config, log)
    scheduler.workqueue = _RealtimeFirst()
    return scheduler


#: whether the tests this process runs include real-time ones (set once collected)
_HAS_REALTIME = pytest.StashKey[bool]()


#: how many real-time tests were collected
_N_REALTIME = pytest.StashKey[int]()


def pytest_collection_finish(session: pytest.Session) -> None:
    n = sum(_group_of(i) == REALTIME for i in session.items)
    session.config.stash[_N_REALTIME] = n
    session.config.stash[_HAS_REALTIME] = n > 0


def _group_of(item: pytest.Item) -> str | None:
    group = item.get_closest_marker("xdist_group")
    return None if group is None else str(group.args[0])


#: the environment variable naming a private directory, made by the controlling process, in which
#: the worker that runs the real-time group marks it done (the other workers then stop yielding)
_FLAGS_ENV = "RIG_TEST_FLAGS_DIR"
_REALTIME_DONE = "realtime-done"
#: how many real-time tests this process has run to the end
_REALTIME_RUN = pytest.StashKey[int]()


def pytest_configure(config: pytest.Config) -> None:
    """SIGHUP back to its default (a suite started under nohup would hand its `rig` processes an
    ignored SIGHUP, and the hangup tests would see runs that cannot hang up); the controller (or
    a run without xdist) makes the flag directory its workers inherit."""
    if signal.getsignal(signal.SIGHUP) is signal.SIG_IGN:
        signal.signal(signal.SIGHUP, signal.SIG_DFL)
    if os.environ.get("PYTEST_XDIST_WORKER") or os.environ.get(_FLAGS_ENV):
        return
    flags = tempfile.mkdtemp(prefix="meha-rig-tests-")  # 0700, made exclusively
    os.environ[_FLAGS_ENV] = flags
    # the model-run cache (rig.session.model_runs) of this suite alone: shared by its workers and
    # `rig` processes, never the user's; kept between runs (a run's key covers the model's sources,
    # the caller's and the versions: never a stale hit), so that a run again does not recompute
    # the shipped protocols' stroke plans (~10 CPU s of the fast lane). A cold run: remove it.
    os.environ["RIG_MODEL_CACHE"] = str(MODEL_RUNS)
    config.add_cleanup(lambda: shutil.rmtree(flags, ignore_errors=True))
    _start_model_warm_up(config, Path(flags))


#: the suite's model-run cache, kept between runs (beside pytest's own cache, ignored by git)
MODEL_RUNS = TESTS.parent / ".pytest_cache" / "model-runs"


#: the flag the controller's model warm-up leaves (its exit code in it) once it has ended
_MODEL_WARM = "model-warm"
#: what the warm-up process runs: the model's kernel compiled into the disk cache, unless the
#: cache has it already (a query that reads the cache's index and loads nothing)
WARM_UP_MODEL = "import model\nif not model.is_compiled():\n    model.warm_up()"
#: how long a test waits for it: a generous budget (a cold compile under load took ~70 s)
MODEL_WARM_BUDGET_S = 600.0


def _start_model_warm_up(config: pytest.Config, flags: Path) -> None:
    """The model's kernel compiled once, into the disk cache every process of the suite reads,
    by one process the controller starts before any test: on a cold cache (a fresh clone) every
    worker and every `rig` process it started compiled the same kernel at once (tens of seconds
    each at load), each until the first had written it. It runs while the workers collect; each
    waits for it before its first test (`_wait_model_warm`). Tests of the compile itself use
    caches of their own (tests/model/test_compile.py, the Ctrl-C-while-compiling test)."""
    flag = flags / _MODEL_WARM
    if os.environ.get("NUMBA_DISABLE_JIT", "0") not in ("", "0"):
        flag.write_text("0\n")  # nothing to compile
        return
    proc = subprocess.Popen(
        [sys.executable, "-c", WARM_UP_MODEL],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )

    def wait() -> None:
        rc = proc.wait()
        with contextlib.suppress(OSError):  # (the directory is gone once the run has ended)
            flag.write_text(f"{rc}\n")

    threading.Thread(target=wait, name="model-warm-up", daemon=True).start()

    def stop() -> None:  # a run shorter than the compile does not leave it behind
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    config.add_cleanup(stop)


@cache
def _wait_model_warm() -> None:
    """Until the controller's model warm-up has ended (once per process). If it failed, the
    tests compile or fail on their own, as without it."""
    flags = os.environ.get(_FLAGS_ENV)
    if flags is None:
        return
    flag, t_end = Path(flags) / _MODEL_WARM, time.monotonic() + MODEL_WARM_BUDGET_S
    while not flag.exists() and time.monotonic() < t_end and Path(flags).is_dir():
        time.sleep(0.1)


def _realtime_done() -> bool:
    flags = os.environ.get(_FLAGS_ENV)
    return flags is not None and (Path(flags) / _REALTIME_DONE).exists()


def pytest_runtest_setup(item: pytest.Item) -> None:
    """A worker of `pytest -n 3` that runs anything but the real-time group yields the CPU to
    the one that runs it while it runs (the fast lane alone is not niced); once the real-time
    group is done, it takes its share again. Every test waits for the model warm-up first."""
    _wait_model_warm()
    if not (os.environ.get("PYTEST_XDIST_WORKER") and item.config.stash.get(_HAS_REALTIME, False)):
        return
    if _realtime_done():
        _unnice_cpu_worker()
    elif _group_of(item) not in (None, REALTIME):
        _nice_cpu_worker()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """The worker that runs the real-time group marks it done after its last test's teardown
    (the group runs on one worker: xdist's loadgroup)."""
    yield
    if _group_of(item) != REALTIME or not os.environ.get(_FLAGS_ENV):
        return
    run = item.config.stash.get(_REALTIME_RUN, 0) + 1
    item.config.stash[_REALTIME_RUN] = run
    if run == item.config.stash.get(_N_REALTIME, -1):
        with contextlib.suppress(FileExistsError):
            (Path(os.environ[_FLAGS_ENV]) / _REALTIME_DONE).touch(exist_ok=False)


@cache
def _nice_cpu_worker() -> None:
    """At nice 15, and in a session of its own at autogroup nice 15: on a machine that schedules
    by session (Linux's autogroup, as here) nice ranks processes only within their session, and
    a `rig` a test starts has a session of its own. Without this a wall-clock run got about one
    core of two beside this worker and tripped a CAN heartbeat (0.36 s silent, 0.3 s allowed)."""
    with contextlib.suppress(OSError):
        os.setsid()  # (the worker is no group leader; a pty it opens does not become its terminal)
    _set_nice(CPU_GROUP_NICE)


@cache
def _unnice_cpu_worker() -> None:
    """Back to nice 0 once the real-time group is done: beside another user's CPU-bound
    processes a worker left at nice 15 got ~2 % of the machine and the rest of the suite
    would not finish (issue 27). Lowering a nice takes CAP_SYS_NICE (root, as on CI) or an
    RLIMIT_NICE that allows it; without either the worker stays at nice 15."""
    if _nice_cpu_worker.cache_info().currsize:  # it was niced
        _set_nice(0)


def _set_nice(nice: int) -> None:
    with contextlib.suppress(OSError):
        Path("/proc/self/autogroup").write_text(f"{nice}\n")
    with contextlib.suppress(OSError):
        os.setpriority(os.PRIO_PROCESS, 0, nice)
