"""The limits in force on a run: the stricter of the protocol's and the rig file's, and the plan
checked against them before anything moves.

Three things are called limits, each in its own place: the protocol's `limits:` block
(`rig.protocol.schema.ProtocolLimits`, the YAML schema), the rig file's hard limits
(`drivers.bench.rigfile.RigLimits`) and, here, what a run obeys: `LimitsInForce`, made once by `effective_limits` (`rig.protocol.load.load_on_rig` does it
for `rig check` and `rig run`) and handed to the runner.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from model.units import MPA_TO_PA

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig
    from rig.protocol.plan import Plan

__all__ = ["LimitsInForce", "LimitsError", "effective_limits", "check_plan"]


class LimitsError(ValueError):
    """The plan cannot run on this rig: a step is outside the limits in force."""


@dataclass(frozen=True)
class LimitsInForce:
    """The limits in force: the stricter of the protocol's and the rig's, in SI units.
    `source[name]` says which one set it ('protocol', 'rig' or 'both')."""

    max_pressure_pa: float
    max_coil_current_a: float
    max_vpp_v: float
    min_frequency_hz: float
    max_frequency_hz: float
    max_load_kg: float
    sensor_timeout_s: float
    max_output_v: float = math.inf  # generator output window, |bias| + Vpp/2
    source: dict[str, str] = field(default_factory=dict)

    def describe(self) -> list[str]:
        s = self.source
        return [
            f"  pressure      <= {self.max_pressure_pa / MPA_TO_PA:g} MPa ({s.get('max_pressure_pa', '?')})",
            f"  coil current  <= {self.max_coil_current_a:g} A ({s.get('max_coil_current_a', '?')})",
            f"  drive         <= {self.max_vpp_v:g} Vpp ({s.get('max_vpp_v', '?')})",
            f"  frequency     {self.min_frequency_hz:g} .. {self.max_frequency_hz:g} Hz",
            f"  load mass     <= {self.max_load_kg:g} kg ({s.get('max_load_kg', '?')})",
            f"  sensor silent > {self.sensor_timeout_s:g} s trips (rig)",
        ]

    def as_dict(self) -> dict[str, float]:
        return {
            k: getattr(self, k)
            for k in (
                "max_pressure_pa",
                "max_coil_current_a",
                "max_vpp_v",
                "min_frequency_hz",
                "max_frequency_hz",
                "max_load_kg",
                "sensor_timeout_s",
                "max_output_v",
            )
        }


def _pick(proto: float, rig: float, stricter: Callable[[float, float], float]) -> tuple[float, str]:
    v = stricter(proto, rig)
    if proto == rig:
        return v, "both"
    return v, ("protocol" if v == proto else "rig")


def effective_limits(plan: Plan, config: RigConfig) -> LimitsInForce:
    """The stricter of the plan's limits (`plan.limits_si`) and the rig file's hard limits
    (`config.limits`, MPa) for each quantity."""
    p = plan.limits_si
    r = config.limits
    src: dict[str, str] = {}
    vals: dict[str, float] = {}
    for name, pv, rv, fn in (
        ("max_pressure_pa", p["max_pressure_pa"], r.max_pressure_mpa * MPA_TO_PA, min),
        ("max_coil_current_a", p["max_coil_current_a"], r.max_coil_current_a, min),
        ("max_vpp_v", p["max_vpp_v"], r.max_vpp_v, min),
        ("min_frequency_hz", p["min_frequency_hz"], r.min_frequency_hz, max),
        ("max_frequency_hz", p["max_frequency_hz"], r.max_frequency_hz, min),
        ("max_load_kg", p["max_load_kg"], r.max_load_kg, min),
    ):
        vals[name], src[name] = _pick(float(pv), float(rv), fn)
    max_out = float(config.generator.max_output_v)
    return LimitsInForce(
        sensor_timeout_s=float(r.sensor_timeout_s), max_output_v=max_out, source=src, **vals
    )


def check_plan(plan: Plan, lim: LimitsInForce) -> None:
    """Raise LimitsError if any step's setpoints are outside the limits in force."""
    problems: list[str] = []
    for s in plan.steps:
        sp = s.setpoints
        what = []
        if sp.vpp_v > lim.max_vpp_v:
            what.append(
                f"vpp_v = {sp.vpp_v:g} V is above max_vpp_v = {lim.max_vpp_v:g} V "
                f"({lim.source.get('max_vpp_v')})"
            )
        if not lim.min_frequency_hz <= sp.frequency_hz <= lim.max_frequency_hz:
            what.append(
                f"frequency_hz = {sp.frequency_hz:g} Hz is outside "
                f"{lim.min_frequency_hz:g}..{lim.max_frequency_hz:g} Hz"
            )
        if sp.load_kg > lim.max_load_kg:
            what.append(
                f"load_kg = {sp.load_kg:g} kg is above max_load_kg = "
                f"{lim.max_load_kg:g} kg ({lim.source.get('max_load_kg')})"
            )
        peak = abs(sp.bias_v) + sp.vpp_v / 2
        if peak > lim.max_output_v + 1e-12:
            what.append(
                f"|bias| + Vpp/2 = {peak:g} V is beyond the generator's output window "
                f"±{lim.max_output_v:g} V (rig file)"
            )
        problems += [f"{s.describe()}: {w}" for w in what]
    if problems:
        more = f"\n... and {len(problems) - 10} more" if len(problems) > 10 else ""
        raise LimitsError(
            "the protocol exceeds the rig's hard limits:\n" + "\n".join(problems[:10]) + more
        )
