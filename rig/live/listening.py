"""The live twin as the runner's listener (rig/run/listener.py): the documents a run emits
(rig/run/listener_docs.py) routed to `Live`'s hooks, and what a drain hands back.

Like bluesky's document router (`callbacks/core.py`), one function turns each kind of document
into the call that handles it; unlike bluesky's callbacks, the listener answers: `drain` hands the
runner the twin's model and residual blocks, the residual bands' verdicts (the residual interlock
trips on an abort), the closed residual windows and, when asked, a step's results.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, assert_never

from rig.run.listener_docs import (
    BlocksMeasured,
    Document,
    Drained,
    MeasureBegan,
    MeasureEnded,
    RigAttached,
    RunStateChanged,
    SessionOpened,
    StepBegan,
    SweepPoint,
    Until,
    WindowsDiscarded,
)

if TYPE_CHECKING:
    from rig.live.residuals import Live

__all__ = ["route", "drain"]


def route(live: Live, doc: Document) -> None:
    """Hand one document to the hook of `live` that handles it."""
    match doc:
        case RigAttached(channels):
            live.attach(dict(channels))
        case SessionOpened(h5_path):
            live.on_session(h5_path)
        case StepBegan(step, applied, t_apply_s):
            live.begin_step(step, dict(applied), t_apply_s)
        case BlocksMeasured(step, blocks):
            live.measured(step, list(blocks))
        case MeasureBegan(step, t0_s, t1_s):
            live.begin_measure(step, t0_s, t1_s)
        case MeasureEnded(step, t0_s, t1_s):
            live.end_measure(step, t0_s, t1_s)
        case WindowsDiscarded(upto_step):
            live.forget_windows(upto_step)
        case SweepPoint(axis, x, measured_lpm, model_lpm):
            live.sweep_point(axis, x, measured_lpm, model_lpm)
        case RunStateChanged(state, cause, step, t_s, held, output_on):
            live.run_state(state, cause, step, t_s, held, output_on)
        case _:
            assert_never(doc)


def drain(live: Live, until: Until | None) -> Drained:
    """What `live` has for the runner (each event and window once), after waiting as `until`
    says: the stream or the twin ready, a step's results (computed), or whether they came."""
    ready, results = True, None
    if until is None:
        blocks = live.poll()
    elif until.what == "stream":
        blocks, ready = [], live.wait_stream(until.timeout_s, stop=until.stop)
    elif until.what == "twin":
        blocks, ready = [], live.wait_ready(until.timeout_s, stop=until.stop)
    elif until.step is None:
        raise ValueError(f"Until({until.what!r}) needs a step")
    elif until.what == "result":
        results, blocks = live.step_result(until.step, until.timeout_s)
    else:  # arrived
        ready = live.result_ready(until.step)
        blocks = live.take_pending()
    events, live.events = live.events, []
    windows, live.windows = live.windows, []
    return Drained(blocks, events, windows, dict(live.channels), ready, results)
