"""The cylinder's stroke a protocol needs: what each step needs, and whether it can fit.

A step's need: the model's steady flow at its setpoints (the nominal parameters; one operating
point per distinct setting, ~20 ms each) over its whole duration (settle + measure), divided by
the piston area A_L and multiplied by the rig file's `cylinder.need_factor`. That is
conservative: the flow builds up during the settle. Its direction: the sign of the flow, times
the direction the piston moves under positive flow (x_L grows in the model; on a real bench it is
learnt from the data: rig.run.stroke.StrokeKeeper).

`rig check` and `rig run` (rig.protocol.load.load_on_rig) refuse a step that cannot fit even
from the re-centre position; the runner keeps the stroke while it runs (rig.run.stroke).
"""

from __future__ import annotations

import functools
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from drivers.bench.stroke import travel_of

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from rig.protocol.plan import Plan, Step


@dataclass(frozen=True)
class StepTravel:
    """What one step needs of the stroke: need_m [m] in direction (+1: x_L grows under the
    model's convention, -1, 0: no flow), from the expected flow flow_m3s; travel_m [m] the
    model's travel over the step (need_m without need_factor)."""

    index: int
    need_m: float
    direction: int
    flow_m3s: float
    travel_m: float


@functools.lru_cache(maxsize=1)
def _model():
    from model import Model, load_params

    return Model(load_params())


@functools.lru_cache(maxsize=4096)
def expected_flow_m3s(
    frequency_hz: float, vpp_v: float, bias_v: float, accumulator_pa: float, load_kg: float
) -> float:
    """The model's steady mean flow [m^3/s] at one setting (nominal parameters)."""
    from model import M3S_TO_LPM, Conditions

    from rig.session import model_runs

    if frequency_hz <= 0 or vpp_v <= 0:
        return 0.0
    cond = Conditions(frequency_hz, vpp_v, bias_v, accumulator_pa, load_kg)
    # kept on disk: a protocol run again plans its stroke without the model (rig.session.model_runs)
    key = model_runs.run_key(repr(("expected_flow_m3s", _model().params, cond)), __file__)
    hit = model_runs.get(key)
    if hit is not None and isinstance(hit.get("flow_m3s"), float):
        return float(hit["flow_m3s"])
    q = float(_model().operating_point(cond).flow_lpm) / M3S_TO_LPM
    model_runs.put(key, {"flow_m3s": q})
    return q


def step_travel(step: Step, factor: float) -> StepTravel:
    sp = step.setpoints
    q = expected_flow_m3s(sp.frequency_hz, sp.vpp_v, sp.bias_v, sp.accumulator_pa, sp.load_kg)
    travel = abs(q) * step.duration_s / float(_model().params.A_L)
    return StepTravel(step.index, factor * travel, int(np.sign(q)), q, travel)


def plan_travel(plan: Plan, config: RigConfig) -> tuple[StepTravel, ...]:
    return tuple(step_travel(s, float(config.cylinder.need_factor)) for s in plan.steps)


def stroke_problems(
    plan: Plan, config: RigConfig, needs: Iterable[StepTravel]
) -> list[tuple[Step, str]]:
    """The steps that cannot fit in the stroke even from the re-centre position: (step, one
    line naming the stroke needed and the stroke available)."""
    tr = travel_of(config)
    out = []
    for st in needs:
        room = tr.room_m(tr.recentre_to_m, st.direction or 1)
        if st.need_m > room + 1e-12:
            step = plan.steps[st.index]
            out.append(
                (
                    step,
                    f"{step.describe()} needs {st.need_m:.3f} m of stroke ({st.flow_m3s * 6e4:.3g}"
                    f" L/min expected for {step.duration_s:g} s, x need_factor "
                    f"{config.cylinder.need_factor:g}); {room:.3f} m is available from the "
                    f"re-centre position {tr.recentre_to_m:.3f} m (x_L trips outside "
                    f"{tr.low_m:.3f} .. {tr.high_m:.3f} m)",
                )
            )
    return out


def check_stroke(
    plan: Plan, config: RigConfig, rig_path: str | Path | None = None
) -> tuple[StepTravel, ...]:
    """Every step's need; raises ProtocolError (one line per step that cannot fit, at most 10)."""
    from rig.protocol.schema import ErrorItem, ProtocolError

    needs = plan_travel(plan, config)
    bad = stroke_problems(plan, config, needs)
    if bad:
        fname = str(plan.source) if plan.source is not None else None
        rig = f": cylinder of the rig file {rig_path}" if rig_path is not None else ""
        raise ProtocolError([ErrorItem(fname, None, "", f"{msg}{rig}") for _step, msg in bad[:10]])
    return needs


def describe_travel(config: RigConfig, needs: tuple[StepTravel, ...]) -> list[str]:
    """What `rig check` says of the stroke: the travel, the largest need, and how many
    re-centres a real rig would need (from the re-centre position, x_L growing with the flow)."""
    tr = travel_of(config)
    lines = [f"cylinder: {tr.describe()}"]
    if not needs:
        return lines
    big = max(needs, key=lambda st: st.need_m)
    x, n = tr.recentre_to_m, 0
    for st in needs:
        d = st.direction or 1
        if st.need_m > tr.room_m(x, d):
            x, n = tr.recentre_to_m, n + 1
        x += d * st.need_m
    lines.append(
        f"stroke needed: up to {big.need_m:.3f} m a step (step {big.index}, expected "
        f"{big.flow_m3s * 6e4:.3g} L/min, x need_factor {config.cylinder.need_factor:g}); "
        + (
            "re-centred before every step (simulated rig)"
            if config.simulated
            else f"about {n} re-centre(s) expected on this rig (the operator is asked)"
        )
    )
    return lines
