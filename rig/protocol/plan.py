"""The plan a protocol expands to: frozen `Step`s with their setpoints in SI units, the operator
prompts each needs, their durations, and where in the file each setpoint came from."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union


from model.units import MPA_TO_PA
from rig.protocol.schema import Protocol, _g


# --------------------------------------------------------------------------------------------
# the plan


@dataclass(frozen=True)
class Setpoints:
    """What the rig is set to during a step, in SI units."""

    frequency_hz: float
    vpp_v: float
    bias_v: float
    accumulator_pa: float
    load_kg: float

    @property
    def accumulator_mpa(self) -> float:
        return self.accumulator_pa / MPA_TO_PA

    def drive(self) -> tuple[float, float, float]:
        return (self.frequency_hz, self.vpp_v, self.bias_v)


@dataclass(frozen=True)
class Prompt:
    """An action a person must take (and confirm) before a step can run. On the simulated rig
    the runner sets `quantity` to `value` (SI) on the plant directly."""

    kind: Literal["load", "accumulator"]
    quantity: Literal["load_kg", "accumulator_pa"]
    value: float
    text: str

    def __str__(self) -> str:
        return self.text


@dataclass(frozen=True)
class SettleAuto:
    """`settle: auto`: the step leaves settling once the measured flow's cycle-to-cycle drift
    (and the twin's, if one runs) is below tolerance_pct, not before min_s and at the latest at
    max_s (both counted like settle_s, from the drive change; the step's settle_s is max_s)."""

    tolerance_pct: float
    min_s: float
    max_s: float


@dataclass(frozen=True)
class Step:
    """One step of a plan: settle (settle_s, counted from the start of the drive change; the
    drive is ramped during its first ramp_s, only when the drive changes), then measure."""

    index: int
    setpoints: Setpoints
    settle_s: float
    measure_s: float
    ramp_s: float
    prompts: tuple[Prompt, ...] = ()
    sweep: int = 0  # which top-level sweep made it
    repeat: int = 0  # which protocol repeat
    label: str = ""
    settle_auto: SettleAuto | None = None  # None: a fixed settle of settle_s

    # shortcuts
    @property
    def frequency_hz(self) -> float:
        return self.setpoints.frequency_hz

    @property
    def vpp_v(self) -> float:
        return self.setpoints.vpp_v

    @property
    def bias_v(self) -> float:
        return self.setpoints.bias_v

    @property
    def accumulator_pa(self) -> float:
        return self.setpoints.accumulator_pa

    @property
    def load_kg(self) -> float:
        return self.setpoints.load_kg

    @property
    def duration_s(self) -> float:
        """Planned rig time: settle + measure (the ramp is part of the settle; with settle: auto
        the longest: settle_max_s)."""
        return self.settle_s + self.measure_s

    def as_dict(self) -> dict[str, Any]:
        """Flat attributes (units in names) as stored on the step's group in a session file."""
        sp = self.setpoints
        return {
            "index": self.index,
            "frequency_hz": sp.frequency_hz,
            "vpp_v": sp.vpp_v,
            "bias_v": sp.bias_v,
            "accumulator_pa": sp.accumulator_pa,
            "load_kg": sp.load_kg,
            "settle_s": self.settle_s,
            "measure_s": self.measure_s,
            "ramp_s": self.ramp_s,
            "prompts": [p.text for p in self.prompts],
            "sweep": self.sweep,
            "repeat": self.repeat,
            "label": self.label,
            "settle": "auto" if self.settle_auto is not None else "fixed",
            **(
                {
                    "settle_tolerance_pct": self.settle_auto.tolerance_pct,
                    "settle_min_s": self.settle_auto.min_s,
                    "settle_max_s": self.settle_auto.max_s,
                }
                if self.settle_auto is not None
                else {}
            ),
        }

    def describe(self) -> str:
        sp = self.setpoints
        return (
            f"step {self.index} ({_g(sp.frequency_hz)} Hz, {_g(sp.vpp_v)} Vpp, bias "
            f"{_g(sp.bias_v)} V, accumulator {_g(sp.accumulator_mpa)} MPa, load "
            f"{_g(sp.load_kg)} kg)"
        )


Loc = tuple[Union[str, int], ...]  # a place in the protocol, as pydantic writes it


@dataclass(frozen=True)
class StepOrigin:
    """Where in the protocol each setpoint of a step was given (for the file, line and field of
    an error about the step)."""

    frequency_hz: Loc
    vpp_v: Loc
    bias_v: Loc
    accumulator_mpa: Loc
    load_kg: Loc


@dataclass(frozen=True)
class Plan:
    """A validated, expanded protocol."""

    protocol: Protocol
    steps: tuple[Step, ...]
    source: Path | None = None
    text: str | None = None  # the protocol file verbatim (for the session's /meta)
    origins: tuple[StepOrigin, ...] = field(default=(), repr=False, compare=False)

    @property
    def name(self) -> str:
        return self.protocol.name

    @property
    def rig_file(self) -> Path | None:
        """The protocol's rig file, resolved against the protocol file's directory."""
        if self.protocol.rig is None:
            return None
        p = Path(self.protocol.rig)
        if not p.is_absolute() and self.source is not None:
            p = self.source.parent / p
        return p

    @property
    def limits_si(self) -> dict[str, float]:
        lim = self.protocol.limits
        return {
            "max_pressure_pa": lim.max_pressure_mpa * MPA_TO_PA,
            "max_coil_current_a": lim.max_coil_current_a,
            "max_vpp_v": lim.max_vpp_v,
            "min_frequency_hz": lim.min_frequency_hz,
            "max_frequency_hz": lim.max_frequency_hz,
            "max_load_kg": lim.max_load_kg,
        }

    @property
    def total_s(self) -> float:
        """Estimated duration: every step's settle + measure (the ramps run inside the settle
        times; operator prompts not counted)."""
        return round(math.fsum(s.duration_s for s in self.steps), 9)

    @property
    def measure_s(self) -> float:
        return round(math.fsum(s.measure_s for s in self.steps), 9)

    @property
    def settle_s(self) -> float:
        return round(math.fsum(s.settle_s for s in self.steps), 9)

    @property
    def ramp_s(self) -> float:
        """The steps' ramps (part of `settle_s`, not added to it)."""
        return round(math.fsum(s.ramp_s for s in self.steps), 9)

    @property
    def prompt_count(self) -> int:
        return sum(len(s.prompts) for s in self.steps)

    def __len__(self) -> int:
        return len(self.steps)

    def __iter__(self):
        return iter(self.steps)
