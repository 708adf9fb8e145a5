"""What a run records in its session besides the data: the run's attributes (rig, limits in
force, identities), why it stopped (the trip, the safe state and its timing), what acquisition
delivered and lost, and the session of a run whose rig did not connect."""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from drivers.bench.riglike import RigLike, SafeStateReport
from drivers.core.clock import VirtualClock
from rig.protocol.limits import LimitsInForce
from rig.run.results import Trip, safe_timing

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from rig.protocol.plan import Plan
    from rig.session import SessionWriter

__all__ = [
    "Guard",
    "session_attrs",
    "record_stop",
    "safe_attempts_event",
    "acquisition_event",
    "record_failed_connect",
    "to_json",
    "model_facts",
    "calibration_attrs",
    "calibration_events",
]


def to_json(x: object) -> str:
    return json.dumps(x, default=str, sort_keys=True)


class Guard:
    """Runs one cleanup action; its failure is recorded in `errors`, never raised."""

    def __init__(self, errors: list[str]) -> None:
        self.errors = errors

    def __call__(self, what: str, fn: Callable[[], object]) -> None:
        try:
            fn()
        except Exception as e:  # noqa: BLE001
            self.errors.append(f"{what}: {type(e).__name__}: {e}")


def clock_name(rig: RigLike) -> str:
    """wall, paced (virtual time never ahead of real time) or fast (virtual, as fast as it goes)."""
    if not isinstance(rig.clock, VirtualClock):
        return "wall"
    return "paced" if rig.clock.paced else "fast"


def session_attrs(
    rig: RigLike,
    limits: LimitsInForce,
    *,
    virtual: bool,
    area_m2: float,
    extra: Mapping[str, object],
) -> dict[str, object]:
    """The session's attributes of a run (the caller's `extra` last)."""
    attrs: dict[str, object] = {
        "rig_name": str(rig.config.name),
        "actuator_serial": str(rig.config.actuator_serial),
        "rig_simulated": bool(rig.simulated),
        "fast": virtual,  # a virtual clock (paced or fast); which one: `clock`
        "clock": clock_name(rig),
        "limits_in_force": to_json(limits.as_dict()),
        "limits_source": to_json(limits.source),
        "flow_area_m2": area_m2,
        # a step's settle_s counts from the start of its drive ramp (sessions
        # without this attribute: the settle followed the ramp)
        "settle_includes_ramp": True,
    }
    attrs.update(calibration_attrs(rig.config))
    try:
        attrs["identities"] = to_json(rig.identities())
    except Exception as e:  # noqa: BLE001 - identities are informative only
        attrs["identities"] = to_json({"error": f"{type(e).__name__}: {e}"})
    attrs.update(extra)
    return attrs


def safe_attempts_event(
    s: SessionWriter, rep: SafeStateReport, when: str, t_s: float, step: int | None = None
) -> None:
    """Every attempt of one safe state (`kind = "safe_state_attempts"`, JSON: `when` it was
    made, and per attempt its `part`, `attempt`, `t_start_ms` and `t_end_ms` since the safe
    state began (a trip's detection), `ok`, `error`), in the order the attempts ended."""
    attempts = [
        {
            "part": a.part,
            "attempt": a.attempt,
            "t_start_ms": round(1e3 * a.t_start_s, 3),
            "t_end_ms": round(1e3 * a.t_end_s, 3),
            "ok": a.ok,
            "error": a.error,
        }
        for a in rep.log
    ]
    s.event("safe_state_attempts", to_json({"when": when, "attempts": attempts}), t_s, step)


def calibration_attrs(config: "RigConfig") -> dict[str, object]:
    """The calibrations in force (rig file, judged today), each channel's uncertainty budget
    (drivers/bench/calibration.py; docs/sessions.md), and whether a past-due calibration was
    allowed (False unless `rig run --allow-expired-calibration` says so in the caller's extra)."""
    from drivers.bench.calibration import budgets, calibrations_in_force

    return {
        "calibrations": to_json(calibrations_in_force(config)),
        "uncertainty_budgets": to_json({ch: b.to_json() for ch, b in budgets(config).items()}),
        "allow_expired_calibration": False,
    }


def calibration_events(s: SessionWriter, config: "RigConfig", allowed: bool, t_s: float) -> None:
    """One event per channel whose calibration is past due (the run went on: allowed)."""
    from drivers.bench.calibration import expired

    for e in expired(config):
        s.event(
            "calibration_expired",
            f"calibration of {e.channel} expired on {e.due.isoformat()} (certificate "
            f"{e.certificate or 'not given'}): "
            + ("run with --allow-expired-calibration" if allowed else "not refused by the caller"),
            t_s=t_s,
        )


def record_stop(
    s: SessionWriter,
    guard: Guard,
    status: str,
    reason: str,
    trip: Trip | None,
    safe_errors: list[str],
    t_now: float,
    step: int | None,
    final: SafeStateReport | None = None,
) -> None:
    """The trip, the safe state (its timing and attempts after a trip, the final one's
    attempts), why the run stopped."""
    if trip is not None:
        guard("trip event", lambda: s.event("trip", str(trip), t_s=trip.t_s, step=trip.step))
        rep = trip.safe_state
        if rep is not None:
            guard(
                "safe_state event",
                lambda: s.event(
                    "safe_state",
                    "after the trip: " + safe_timing(rep),
                    t_s=trip.t_s,
                    step=trip.step,
                ),
            )
            guard(
                "safe_state_attempts event",
                lambda: safe_attempts_event(s, rep, "after the trip", trip.t_s, trip.step),
            )
    msg = "generator output off, amplifier standby"
    guard(
        "safe_state event",
        lambda: s.event(
            "safe_state",
            msg + ("" if not safe_errors else " - FAILED: " + "; ".join(safe_errors)),
            t_s=t_now,
            step=step,
        ),
    )
    if final is not None:
        guard(
            "safe_state_attempts event",
            lambda: safe_attempts_event(s, final, "at the end of the run", t_now, step),
        )
    if status != "completed":
        guard("stop event", lambda: s.event(status, reason, t_s=t_now, step=step))


def acquisition_event(
    rig: RigLike, s: SessionWriter, t_now: float, echo: Callable[[str], None]
) -> None:
    """What acquisition delivered and lost, into /events; a line on the terminal if the CAN
    side fell behind or lost samples (the samples are flagged or absent, never invented)."""
    d = rig.acquisition_stats()
    s.event("acquisition", to_json(d), t_s=t_now)
    sent, skipped, missing = d["can_sync_sent"], d["can_sync_skipped"], d["can_missing"]
    if skipped or missing:
        total = sent + skipped
        echo(
            f"warning: acquisition fell behind: {skipped} of {total} CAN SYNC slots skipped "
            f"({100.0 * skipped / max(total, 1):.2g} %), {missing} sensor samples missing "
            f"(flagged invalid); this machine is short of CPU for the rig"
        )
    elif sent:
        on_time, slots = d.get("can_sync_on_time", sent), d.get("can_sync_slots", sent)
        echo(
            f"acquisition: {sent} CAN SYNCs ({100.0 * on_time / max(slots, 1):.2f} % "
            f"within half a period of their slot), none skipped, no sample missing"
        )


def record_failed_connect(
    plan: Plan,
    rig_text: str,
    channels: Mapping[str, str],
    out_dir: str | os.PathLike,
    reason: str,
    identified: Sequence[str] = (),
    attrs: Mapping[str, object] | None = None,
) -> Path:
    """The session of a run whose rig did not connect: status failed, the reason, and what was
    opened and identified before it failed (its `connect` event), like a run's start and stop
    documents. No step was run."""
    from rig.session import SessionWriter

    w = SessionWriter.from_plan(
        plan, channels, out_dir, rig_text=rig_text, attrs={**(attrs or {}), "connect_failed": True}
    )
    try:
        w.event("connect", "before it failed: " + ("; ".join(identified) or "nothing opened"))
    finally:
        w.close("failed", f"cannot connect the rig: {reason}")
    return w.path


def model_facts(params_text: str | None, area_m2: float | None) -> tuple[str, float]:
    """The parameter file's text stored in the session and the piston area flow is computed
    with: the nominal model's, unless given."""
    if params_text is None or area_m2 is None:
        from model import load_params
        from model.params import ParameterSet

        if params_text is None:
            params_text = ParameterSet().to_yaml()
        if area_m2 is None:
            area_m2 = float(load_params().A_L)
    return params_text, float(area_m2)
