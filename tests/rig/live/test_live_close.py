"""How the live side ends (rig/live/residuals.py `Live.close`, the twin's and the stream's
processes): the twin and the stream stopped together, and each child process ending at once
after its last word, without an interpreter's teardown."""

from __future__ import annotations

import queue
import threading

import pytest

import rig.live.twin_process as TP
from rig.live import stream_process as SP
from rig.live.residuals import Live
from rig.live.stream import Stream


class _Twin:
    max_lag_s, given_up_total, errors = 0.0, 0, []

    def __init__(self, calls: list[str]) -> None:
        self.calls = calls

    def ask_stop(self) -> None:
        self.calls.append("twin asked to stop")

    def close(self) -> str:
        self.calls.append("twin closed")
        return "exited"


class _Stream:
    def __init__(self, calls: list[str]) -> None:
        self.calls = calls

    def close(self) -> dict:
        self.calls.append("stream closed")
        return {}


def test_the_twin_ends_while_the_stream_closes():
    calls: list[str] = []
    live = Live.__new__(Live)  # (no plan, no processes: close reads the twin and the stream only)
    live.twin, live.stream = _Twin(calls), _Stream(calls)  # type: ignore[assignment]
    live.close()
    assert calls == ["twin asked to stop", "stream closed", "twin closed"]


class _Core:
    """A TwinCore with no model: nothing to compute, no output."""

    current = None

    def __init__(self, *a: object, **k: object) -> None:
        pass

    def warm_up(self) -> None:
        pass

    def step_compute(self) -> bool:
        return False

    def take_output(self) -> list:
        return []

    def take_given_up(self) -> list:
        return []

    def lag_s(self) -> float:
        return 0.0


class _OutQueue(queue.Queue):
    def cancel_join_thread(self) -> None:
        pass


class _Exited(Exception):
    pass


def test_the_twins_process_ends_at_once_after_its_last_word(monkeypatch):
    import drivers.core.children
    import rig.live.twin
    from model import load_params

    monkeypatch.setattr(rig.live.twin, "TwinCore", _Core)
    monkeypatch.setattr(drivers.core.children, "child_init", lambda *a, **k: None)

    def exit_now() -> None:
        raise _Exited

    monkeypatch.setattr(TP, "_exit_now", exit_now)
    inq, outq = queue.Queue(), _OutQueue()
    inq.put(("stop", None))
    with pytest.raises(_Exited):
        TP._worker(inq, outq, load_params().as_dict(), "voltage", 0, False, 60.0)
    said = [outq.get_nowait()[0] for _ in range(outq.qsize())]
    assert said[0] == "ready" and said[-1] == "stopped"


class _Reply:
    def __init__(self) -> None:
        self.sent: list[dict] = []

    def send(self, x: dict) -> None:
        self.sent.append(x)


def test_a_stream_child_is_done_once_its_stream_finished_closing(tmp_path):
    s = Stream("save", path=tmp_path / "x.rrd", channels={"p_h": "Pa"})
    assert SP._worker_left()  # its worker runs
    child, reply = SP._Child(stream=s), _Reply()
    assert SP._finish(child, reply) is True  # (its worker flushed and disconnected)
    assert not SP._worker_left() and reply.sent and "sent_blocks" in reply.sent[0]
    assert (tmp_path / "x.rrd").stat().st_size > 0
    assert SP._finish(SP._Child(), _Reply()) is True  # never opened: nothing left


def test_a_stream_child_whose_worker_is_still_writing_is_not_done():
    release = threading.Event()
    worker = threading.Thread(target=release.wait, name="rerun-stream", daemon=True)
    worker.start()  # (a Stream's worker whose close timed out)

    class Writing:
        def close(self, timeout: float | None = None) -> None:
            return None

    try:
        assert SP._finish(SP._Child(stream=Writing()), _Reply()) is False  # type: ignore[arg-type]
    finally:
        release.set()
        worker.join()
    assert SP._finish(SP._Child(stream=Writing()), _Reply()) is True  # type: ignore[arg-type]
