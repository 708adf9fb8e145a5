"""On a virtual clock (--fast, paced) rig time passes only while the runner waits for it: the
runner's own work (prompts, writing, the step line, waiting for the twin) costs wall time, never
rig time, so a busy machine gives the same rig time as a quiet one. Before, 32.4 s of
sweep_200Hz took 54-65 s of rig time at load 5-10 (the gaps after operator actions growing)."""

from __future__ import annotations

import threading
import time

from drivers.bench.fake import FakeRig
from rig import session as S
from tests.rig.run.test_runner import protocol_text, run_fake


class Master(threading.Thread):
    """The simulated rig's SYNC master on a virtual clock: moves time on, 1 ms a SYNC, as fast
    as the clock's holders let it (it waits at a hold, as the real one does)."""

    def __init__(self, rig: FakeRig) -> None:
        super().__init__(daemon=True)
        self.rig, self.stop = rig, threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            self.rig.clock.advance_to(self.rig.clock.now() + 0.001)
            time.sleep(0.0002)  # ~5x real time at most, as --fast goes


def test_the_runners_own_work_costs_no_rig_time(tmp_path, monkeypatch):
    sweeps = "  - axis: load_kg\n    values: [0, 2, 4]\n"  # a prompt before every step
    rig = FakeRig()
    rig.clock.hold_timeout_s = 30.0  # a holder is waited for (a stall is not a dead holder)
    from rig.run import prompts as Pr

    slow = Pr.Prompts.handle

    def handle(self, step, event, poll, *more):  # a machine that stalls 0.3 s at every prompt
        time.sleep(0.3)
        return slow(self, step, event, poll, *more)

    monkeypatch.setattr(Pr.Prompts, "handle", handle)
    master = Master(rig)
    master.start()
    try:
        _plan, _rig, out = run_fake(tmp_path, protocol_text(sweeps=sweeps, settle=0.2), rig=rig)
    finally:
        master.stop.set()
        master.join(5)
    assert out.status == "completed", out.reason
    with S.open(out.path) as s:
        sm = s.summary
    # every step takes its settle and measure, plus at most what the end-of-measurement wait
    # lets run on (WAIT_SLACK_S bounds it: the fake's data are never late, so a few ms quiet;
    # 0.038 s beside two CPU-bound processes, load 6, while a starved runner polled them in)
    extra = (sm["t_end_s"] - sm["t_start_s"]) - (sm["settle_s"] + sm["measure_s"])
    assert (extra.abs() < 0.25).all(), extra  # was ~1.5 s a step: 0.3 s of wall at ~5x
    gaps = sm["t_start_s"].to_numpy()[1:] - sm["t_end_s"].to_numpy()[:-1]
    # the end-of-measurement wait lets rig time run on (up to WAIT_SLACK_S) until a starved
    # runner has polled the data in: beside two CPU-bound processes (load 6) one gap was 0.076 s.
    # The defect this guards against cost ~1.5 s a step (0.3 s of wall at ~5x)
    assert (gaps < 0.25).all(), gaps
