"""The live twin: its pure functions, and the twin against the simulated rig."""

import math
import os
import time

import numpy as np
import pytest

from drivers.bench.rig import Rig
from drivers.core.blocks import Block
from model import load_params
from rig.live.twin import StepInput, TwinCore
from rig.live.twin_process import TwinProcess
from rig.live.twin_stats import cycle_window, fundamental_phase, residual_stats


def test_cycle_window_whole_cycles_ending_at_t1():
    w0, w1, n = cycle_window(1.0, 1.5, 225.0)
    assert n == 112 and w1 == 1.5 and w0 == pytest.approx(1.5 - 112 / 225.0)
    assert cycle_window(0.0, 1.0, 0.0) == (0.0, 1.0, 0)


@pytest.mark.parametrize("phase", [-2.5, 0.0, 0.7, 3.0])
def test_fundamental_phase_recovered(phase):
    t = np.arange(0, 0.05, 1e-4)
    y = 2.4 + 1.7 * np.sin(2 * math.pi * 225 * t + phase)
    ph, amp = fundamental_phase(t, y, 225.0)
    assert math.remainder(ph - phase, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert amp == pytest.approx(1.7)


def test_residual_stats_closed_form():
    m = np.array([1.0, 2.0, 3.0, 4.0])
    r = np.array([0.5, -0.5, 0.5, -0.5])
    s = residual_stats(r, m)
    assert s["bias"] == 0.0 and s["rmse"] == pytest.approx(0.5)
    assert s["nrmse"] == pytest.approx(0.5 / 3.0)
    assert s["r2"] == pytest.approx(1 - 0.25 / np.var(m))


def run_step(rig, twin, f=225.0, vpp=6.0, settle=0.3, measure=0.5, process=False):
    # rig time stands still while the instruments are set, as the runner has it (Runner._frozen):
    # on a busy machine virtual time ran on meanwhile, and the twin was told a late drive change
    rig.clock.hold("test-apply", rig.clock.now())
    try:
        a = rig.apply_drive(f, vpp, vpp / 2)
        rig.drive_on()
        t_apply = rig.clock.now()
    finally:
        rig.clock.release("test-apply")
    plant = rig.plant.conditions
    inp = StepInput(
        0, t_apply, a.frequency_hz, a.vpp_v, a.offset_v, a.gain, plant.accumulator_pa, plant.load_kg
    )
    twin.begin_step(inp)
    t0, t1 = t_apply + settle, t_apply + settle + measure
    out = []
    while rig.clock.now() < t1 + 0.05:
        blocks = rig.read_blocks()
        twin.feed(blocks)
        if process:
            out += twin.poll()
        else:
            while twin.step_compute():
                pass
            out += twin.take_output()
        time.sleep(0.005)
    twin.feed(rig.read_blocks())
    if process:
        twin.end_measure(0, t0, t1)
        # beside CPU-bound neighbours the twin's process gets a share of a core (at its old nice
        # 10 it took more than 20 s once); 90 s bounds a hang
        r, more = twin.wait_result(0, 90.0)
        return r, out + more
    while twin.step_compute():
        pass
    twin.set_measure_window(0, t0, t1)
    return twin.finish_step(0), out + twin.take_output()


def test_twin_matches_a_plant_with_the_same_parameters():
    with Rig.open(fast=True) as rig:
        rig.start()
        r, out = run_step(rig, TwinCore(load_params()))
    noise = rig.config.simulation.pressure_noise_pa
    # the plant and the twin start the step from different histories (the plant was at rest with
    # no current, the twin at the bias equilibrium); after a 0.3 s settle they agree to 1 %
    assert abs(r["flow_error_pct"]) < 1.0
    for ch in ("p_ch", "p_h"):
        # the residual is the sensor noise (sigma 2 kPa, 0.4 % of the ~0.5 MPa swing) plus the
        # alignment of the two clocks' stamps: p_h moves at up to ~300 MPa/s, so a few us of
        # stamping error of the coil-current stream (which sets the twin's phase) add a few kPa.
        # 1.5 % of the range bounds both; a wrong phase or level gives tens of percent
        assert r[f"res_{ch}_rmse"] > 0.5 * noise, ch  # the noise is really there
        assert r[f"res_{ch}_nrmse"] < 0.015, ch
        assert r[f"res_{ch}_r2"] > 0.99
    assert r["res_i_coil_rmse"] < 2 * rig.config.simulation.current_noise_a
    kinds = {k for k, _, _ in out}
    assert kinds == {"model", "residual"}
    chans = {b.channel for _, _, b in out}
    assert {"p_ch", "p_h", "p_l", "p_acc", "x_L", "v_L", "i_coil", "flow"} <= chans


def test_perturbed_cylinder_area_gives_a_flow_residual_of_the_expected_sign_and_size(tmp_path):
    """A plant whose cylinder area is 20 % smaller moves its piston faster for the same pumped
    volume: the flow from the displacement (nominal area x velocity) reads ~1/0.8 = 1.25 times the
    model's, less what the higher pressure per kg costs (free load: little)."""
    from drivers.bench.rigfile import builtin_path

    text = builtin_path().read_text()
    A = load_params().A_L
    f = tmp_path / "rig.yaml"
    f.write_text(
        text.replace("  set: []", f"  set: [A_L={0.8 * A}]").replace("meha-sim", "meha-perturbed")
    )
    with Rig.open(f, fast=True) as rig:
        rig.start()
        r, _ = run_step(rig, TwinCore(load_params()))
    assert 15.0 < r["flow_error_pct"] < 35.0, r["flow_error_pct"]


def test_twin_process_keeps_up_and_reports_lag():
    params = load_params()
    twin = TwinProcess(params)
    try:
        with Rig.open(fast=True) as rig:
            rig.start()
            r, out = run_step(rig, twin, process=True)
    finally:
        twin.close()
    assert r is not None and r["model_complete"]
    assert abs(r["flow_error_pct"]) < 1.0
    assert twin.max_lag_s < 1.0
    assert not twin.errors
    assert any(k == "residual" and b.channel == "p_h" for k, _, b in out)


def test_twin_process_runs_at_the_rigs_own_priority():
    """The twin is the product (the stream, a view, is the one niced): its process is not niced
    below the rig's. At nice 10, two CPU-bound neighbours left it seconds behind."""
    import os

    twin = TwinProcess(load_params())
    try:
        assert _polled(twin, lambda: twin.ready, 90.0)  # (a budget: the warm-up loads the model)
        child = os.getpriority(os.PRIO_PROCESS, twin._proc.pid)
    finally:
        twin.close()
    assert child == os.getpriority(os.PRIO_PROCESS, 0)


def test_twin_results_kept_for_the_last_steps_only():
    """A run of hours: the twin's per-step results are kept for the last KEEP_RESULTS steps
    (the runner takes each as its step closes), not for every step of the run."""
    import queue

    from rig.live.twin_process import KEEP_RESULTS

    twin = object.__new__(TwinProcess)  # its link only: no process
    twin._out, twin.results, twin.errors = queue.Queue(), {}, []
    twin.lag_s = twin.max_lag_s = 0.0
    twin._silent_since = None
    for i in range(5 * KEEP_RESULTS):
        twin._out.put(("result", i, {"flow_lpm_model": 0.5}))
        twin.poll()
        assert i in twin.results
    assert sorted(twin.results) == list(range(4 * KEEP_RESULTS, 5 * KEEP_RESULTS))


def test_the_twin_keeps_its_last_finished_steps_only():
    """A run of hours: each finished step's results and model state stay only while a later
    step may start from them (KEEP_DONE), not for the whole run; every step is still computed
    and finished, and an unfinished step is never let go."""
    from rig.live.twin import KEEP_DONE

    core = TwinCore(load_params())
    t = 0.0
    for i in range(3 * KEEP_DONE):
        core.begin_step(StepInput(i, t, 225.0, 6.0, 3.0, 1.0, 0.4e6, 0.0))
        core.steps[i].phase = 0.0  # (no coil current fed: the drive's phase given)
        core.set_measure_window(i, t + 0.01, t + 0.02)
        # one sample after the window: the model computes up to it
        late = ("p_h", np.array([t + 0.03]), np.zeros(1), np.ones(1, bool), "Pa")
        core.steps[i].pending.append(late)
        while core.step_compute():
            pass
        assert core.steps[i].t_done >= t + 0.02
        core.steps[i].pending.clear()
        assert core.finish_step(i) is not None, i
        assert len(core.steps) <= KEEP_DONE and i in core.steps
        t += 0.03
    assert sorted(core.steps) == list(range(2 * KEEP_DONE, 3 * KEEP_DONE))
    # a step begun, not finished, stays however many finish after it
    core.begin_step(StepInput(99, t, 225.0, 6.0, 3.0, 1.0, 0.4e6, 0.0))
    core._forget()
    assert 99 in core.steps


def _begin(core: TwinCore, i: int, t: float, measure_s: float) -> None:
    """Step i begun at rig time t and its measure window [t, t + measure_s] known (the drive's
    phase given: no coil current is fed)."""
    core.begin_step(StepInput(i, t, 225.0, 6.0, 3.0, 1.0, 0.4e6, 0.0))
    core.steps[i].phase = 0.0
    core.set_measure_window(i, t, t + measure_s)


def test_a_twin_too_far_behind_gives_up_its_oldest_steps():
    """Steps of 1 s begun with nothing computed (a twin with no CPU): once the work not done
    before the newest step is over max_behind_s, the oldest steps are given up, never the
    newest, and the backlog left is at most max_behind_s; a given-up step gives no result and is
    let go, and the next step is computed from the bias equilibrium."""
    core = TwinCore(load_params(), max_behind_s=3.5)
    for i in range(10):
        _begin(core, i, float(i), 1.0)
        undone = [k for k in core.order if not core._done(core.steps[k])]
        # each step has 1 s of work: at most 3 (3 s <= 3.5 s) before the newest stay
        assert undone == list(range(max(0, i - 3), i + 1)), (i, undone)
    assert core.given_up_total == 6 and core.take_given_up() == [0, 1, 2, 3, 4, 5]
    assert core.take_given_up() == []
    assert all(core.finish_step(k) is None for k in range(6))
    assert 0 not in core.steps  # let go (KEEP_DONE finished or given up are kept at most)
    # the model goes on with the oldest step kept (6), from the bias equilibrium at its start
    core.feed([Block("p_h", np.array([6.5]), np.zeros(1), np.ones(1, bool), "Pa")])
    assert core.step_compute() and core.current == 6
    assert core.steps[6].state.t == pytest.approx(6.0 + core.chunk_s)


def test_a_long_pause_between_steps_is_not_work_behind():
    """An operator's prompt of 10 minutes between two steps: the earlier step's backlog is its
    own unfinished measure window, not the time gone by, and nothing is given up."""
    core = TwinCore(load_params(), max_behind_s=3.5)
    _begin(core, 0, 0.0, 1.0)
    _begin(core, 1, 600.0, 1.0)
    assert core.given_up_total == 0 and not core._done(core.steps[0])


def test_the_twin_process_says_which_steps_it_gave_up_and_is_not_waited_for():
    """Through the process: steps of 1 s with nothing measured (the model has nothing to
    reach), max_behind_s 2.5: steps 0-2 are given up as 3-5 begin, the rig's side hears it,
    and waiting for a given-up step's result returns at once, with nothing."""
    twin = TwinProcess(load_params(), max_behind_s=2.5)
    try:
        assert _polled(twin, lambda: twin.ready, 60.0), twin.errors  # (numba loads the model)
        for i in range(6):
            twin.begin_step(StepInput(i, float(i), 225.0, 6.0, 3.0, 1.0, 0.4e6, 0.0))
            twin.end_measure(i, float(i), i + 1.0)
        assert _polled(twin, lambda: twin.given_up_total >= 3, 30.0), twin.given_up
        r, _, naps = _wait_result_counting_naps(twin, 0, 30.0)
    finally:
        twin.close()
    assert r is None and sorted(twin.given_up) == [0, 1, 2] and twin.given_up_total == 3
    assert naps == 0  # a given-up step is not waited for: wait_result's loop never slept
    assert not twin.errors


def _wait_result_counting_naps(twin: TwinProcess, index: int, timeout_s: float):
    """twin.wait_result(index, timeout_s) and how often its loop slept (0: it did not wait)."""
    from rig.live import twin_process

    naps = []
    real = twin_process.time

    class _Time:  # twin_process's `time`, its sleep counted
        monotonic = staticmethod(real.monotonic)

        @staticmethod
        def sleep(s: float) -> None:
            naps.append(s)
            real.sleep(s)

    twin_process.time = _Time  # type: ignore[assignment]
    try:
        r, blocks = twin.wait_result(index, timeout_s)
    finally:
        twin_process.time = real
    return r, blocks, len(naps)


def _polled(twin: TwinProcess, cond, timeout_s: float) -> bool:
    """Poll the twin until `cond()` holds or timeout_s (wall time) passes."""
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        twin.poll()
        if cond():
            return True
        time.sleep(0.02)
    return cond()


def test_a_silent_twin_is_left_alone_while_silent_and_goes_on_when_it_answers(monkeypatch):
    """A twin stopped (SIGSTOP: as starved of the CPU, or hung) for longer than SILENT_S is not
    waited for, but it is not dropped for the rest of the run: it is still told each step, and
    once it runs again it answers, and goes on with the newest steps (the ones it has no data
    for are given up). Both turns are in its errors."""
    import signal

    from rig.live import twin_process

    monkeypatch.setattr(twin_process, "SILENT_S", 1.0)  # (the rig side's check: 10 s in a run)
    twin = TwinProcess(load_params(), max_behind_s=2.5)
    try:
        assert _polled(twin, lambda: twin.ready, 60.0), twin.errors
        os.kill(twin._proc.pid, signal.SIGSTOP)
        try:
            assert _polled(twin, lambda: not twin.alive, 30.0)
            r, _, naps = _wait_result_counting_naps(twin, 0, 30.0)
            assert r is None and naps == 0  # a silent twin is not waited for
            for i in range(6):  # told while it is silent
                twin.begin_step(StepInput(i, float(i), 225.0, 6.0, 3.0, 1.0, 0.4e6, 0.0))
                twin.end_measure(i, float(i), i + 1.0)
        finally:
            os.kill(twin._proc.pid, signal.SIGCONT)
        assert _polled(twin, lambda: twin.alive and twin.given_up_total >= 3, 30.0), twin.errors
    finally:
        twin.close()
    assert sorted(twin.given_up) == [0, 1, 2]
    assert twin.errors[0] == "the twin's process stopped answering (nothing for 1 s)"
    assert twin.errors[1].startswith("the twin's process answered again after ")
