"""Test protocols: the YAML schema, its validation and its expansion into a plan of steps.

A protocol is a YAML file (see docs/protocols.md) read with a *safe* loader only: it can hold
mappings, lists, strings, numbers and booleans, never code, a Python object or a file to write.
It is validated by a strict pydantic schema (unknown keys are errors, numbers must be numbers)
and then expanded into a `Plan`: a tuple of frozen `Step`s with setpoints in SI units
(the accumulator pressure in Pa), the operator prompts each step needs and the durations.
Every step is checked against the protocol's limits before anything is run.

Timing of a step: `settle_s` counts from the moment the drive starts to change (the set-point
change); the drive ramp (`ramp_s`) runs during the first `ramp_s` of it, so `ramp_s` may not be
longer than `settle_s`, and a step takes `settle_s + measure_s` (operator prompts aside).

Bad input never gets further than this module: the YAML is read by the strict reader
(model/yamlsafe.py: no anchors or aliases, nesting bounded, UTF-8 text only, every number finite),
durations are bounded (each at most MAX_DURATION_S; a plan longer than MAX_PLAN_S needs
`allow_long`), the number of steps is counted before anything is expanded.

Public API (for the runner and the CLI):

    resolve(name) -> Path                 # a file, or a protocol shipped with the package
    load(path) -> Plan                    # read + validate + expand + check the protocol's limits
    load_on_rig(path, rig_file) -> RigPlan   # the same, then the rig's limits: what check and run use
    check_limits(plan, limits, rig_path)  # every step against the limits in force (file, line, field)
    parse(text, source=None) -> Plan      # the same from a string
    expand(protocol) -> Plan              # a validated Protocol model -> Plan
    shipped() -> list[Path]               # the shipped protocol files
    ProtocolError                         # bad input; str() names file, line, field, what is allowed
"""
from __future__ import annotations

import difflib
import math
import re
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, Union

from pydantic import (BaseModel, ConfigDict, Discriminator, Field, PrivateAttr, Tag,
                      ValidationError, model_validator)

from model import yamlsafe

if TYPE_CHECKING:
    from drivers.rigfile import RigConfig
    from rig.run.runner import Limits as LimitsInForce

__all__ = [
    "ProtocolError", "Protocol", "Limits", "Defaults", "Sweep", "Setpoints", "Prompt", "Step",
    "Plan", "RigPlan", "load", "load_on_rig", "check_limits", "parse", "expand", "resolve",
    "shipped", "AXES", "MAX_STEPS", "MAX_DURATION_S", "MAX_PLAN_S",
]

#: the quantities a sweep can vary (units in the names; the accumulator is in MPa in a protocol)
AXES = ("frequency_hz", "vpp_v", "bias_v", "accumulator_mpa", "load_kg")
#: a protocol may expand to at most this many steps (a typo in a range must not make a huge plan;
#: the longest shipped one has 128): expanding and checking 20,000 takes ~0.3 s of CPU, so a bad
#: step at the end of the longest plan is still refused in well under 2 s
MAX_STEPS = 20_000
#: protocol files larger than this are refused
MAX_FILE_BYTES = yamlsafe.MAX_BYTES
#: a settle, measure or ramp time may be at most this long (one day)
MAX_DURATION_S = 86_400.0
#: a plan longer than this (rig time) is refused unless asked for (`allow_long`, --allow-long)
MAX_PLAN_S = 86_400.0

MPA = 1e6  # Pa per MPa


# --------------------------------------------------------------------------------------------
# errors

@dataclass
class ErrorItem:
    file: str | None
    line: int | None
    field: str
    message: str

    def __str__(self) -> str:
        where = self.file or "<protocol>"
        if self.line is not None:
            where += f":{self.line}"
        return f"{where}: {self.field}: {self.message}" if self.field else f"{where}: {self.message}"


class ProtocolError(ValueError):
    """A protocol that cannot be used. `errors` lists every problem found (file, line, field,
    message); str() gives one line per problem: `file:line: field: message`."""

    def __init__(self, errors: list[ErrorItem] | str):
        if isinstance(errors, str):
            errors = [ErrorItem(None, None, "", errors)]
        self.errors = list(errors)
        super().__init__("\n".join(str(e) for e in self.errors))

    @property
    def file(self) -> str | None:
        return self.errors[0].file if self.errors else None

    @property
    def line(self) -> int | None:
        return self.errors[0].line if self.errors else None

    @property
    def field(self) -> str:
        return self.errors[0].field if self.errors else ""


# --------------------------------------------------------------------------------------------
# schema

class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


NonNeg = Annotated[float, Field(ge=0)]
Pos = Annotated[float, Field(gt=0)]
Seconds = Annotated[float, Field(ge=0, le=MAX_DURATION_S)]
PosSeconds = Annotated[float, Field(gt=0, le=MAX_DURATION_S)]
Name = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")]


class Limits(_Strict):
    """Limits in force for the whole protocol. Every step is checked against them when the
    protocol is loaded; the runner also checks the measurements against them on every sample."""
    max_pressure_mpa: Pos = Field(description="highest pressure anywhere in the circuit, MPa")
    max_coil_current_a: Pos = Field(description="highest coil current, A (checked while running)")
    max_vpp_v: Pos = Field(description="highest drive amplitude, V peak-to-peak")
    min_frequency_hz: NonNeg = Field(description="lowest drive frequency, Hz")
    max_frequency_hz: Pos = Field(description="highest drive frequency, Hz")
    max_load_kg: NonNeg = Field(description="heaviest load mass, kg")

    @model_validator(mode="after")
    def _range(self) -> "Limits":
        if self.min_frequency_hz > self.max_frequency_hz:
            raise ValueError("min_frequency_hz must not be above max_frequency_hz")
        return self


class ResidualBand(_Strict):
    """Residual limits (measured - model). Absent entries are not checked."""
    flow_error_pct: Pos | None = Field(default=None, description="|flow error| of a step, % of the model flow")
    pressure_rms_mpa: Pos | None = Field(default=None, description="RMS pressure residual over a window, any pressure channel, MPa")
    coil_current_rms_a: Pos | None = Field(default=None, description="RMS coil-current residual over a window, A")


class Residuals(_Strict):
    """The live twin's residual bands: leaving `warn` prints a warning; leaving `abort` trips the
    rig like an over-pressure (a residual-driven interlock). Windows are whole pump cycles of the
    measure phase."""
    window_cycles: Annotated[int, Field(ge=1, le=10_000)] = 10
    drive: Literal["voltage", "current"] = Field(
        default="voltage", description="what drives the twin: the generator's settings or the measured coil current")
    warn: ResidualBand = ResidualBand()
    abort: ResidualBand = ResidualBand()


class Defaults(_Strict):
    """Setpoints and durations used where no sweep sets them. `bias_v` left out means Vpp/2."""
    frequency_hz: NonNeg | None = None
    vpp_v: NonNeg | None = None
    bias_v: float | None = None
    accumulator_mpa: Pos | None = None
    load_kg: NonNeg = 0.0
    settle_s: Seconds
    measure_s: PosSeconds
    ramp_s: Seconds = 0.0


class Fixed(_Strict):
    """Setpoints held fixed for one sweep (and everything nested in it)."""
    frequency_hz: NonNeg | None = None
    vpp_v: NonNeg | None = None
    bias_v: float | None = None
    accumulator_mpa: Pos | None = None
    load_kg: NonNeg | None = None


class LinearStep(_Strict):
    """start, start+step, ... up to and including stop (within a rounding tolerance)."""
    start: float
    stop: float
    step: float

    @model_validator(mode="after")
    def _check(self) -> "LinearStep":
        if self.step == 0:
            raise ValueError("step must not be 0")
        if (self.stop - self.start) * self.step < 0:
            raise ValueError("step goes the wrong way: from start it never reaches stop")
        n = (self.stop - self.start) / self.step
        if not math.isfinite(n) or n >= MAX_STEPS:
            raise ValueError(f"{n + 1:.4g} values: at most {MAX_STEPS} are allowed")
        return self

    def _count(self) -> int:
        return int(math.floor((self.stop - self.start) / self.step + 1e-9)) + 1

    def values(self) -> list[float]:
        n = self._count()
        return [_tidy(self.start + i * self.step) for i in range(n)]


class CountRange(_Strict):
    """num values from start to stop inclusive, evenly spaced (log: true for log spacing)."""
    start: float
    stop: float
    num: Annotated[int, Field(ge=1, le=MAX_STEPS)]
    log: bool = False

    @model_validator(mode="after")
    def _check(self) -> "CountRange":
        if self.log and (self.start <= 0 or self.stop <= 0):
            raise ValueError("log spacing needs start > 0 and stop > 0")
        if self.num == 1 and self.start != self.stop:
            raise ValueError("num: 1 needs start == stop")
        if not math.isfinite(self.stop - self.start):
            raise ValueError("stop - start overflows a float: give a range within +-1.0e+308")
        return self

    def values(self) -> list[float]:
        if self.num == 1:
            return [_tidy(self.start)]
        if self.log:
            a, b = math.log(self.start), math.log(self.stop)
            return [_tidy(math.exp(a + (b - a) * i / (self.num - 1))) for i in range(self.num)]
        return [_tidy(self.start + (self.stop - self.start) * i / (self.num - 1))
                for i in range(self.num)]


def _values_kind(v: Any) -> str | None:
    if isinstance(v, (list, tuple)):
        return "list"
    if isinstance(v, dict):
        return "range_step" if "step" in v else "range_num"
    if isinstance(v, (LinearStep, CountRange)):
        return "range_step" if isinstance(v, LinearStep) else "range_num"
    return None


VALUES_FORMS = ("a list of numbers, {start, stop, step} or {start, stop, num} "
                "(add log: true for log spacing)")

Values = Annotated[
    Union[
        Annotated[Annotated[list[float], Field(min_length=1, max_length=MAX_STEPS)], Tag("list")],
        Annotated[LinearStep, Tag("range_step")],
        Annotated[CountRange, Tag("range_num")],
    ],
    Discriminator(_values_kind, custom_error_type="values_form",
                  custom_error_message=f"values must be {VALUES_FORMS}"),
]
_TAGS = {"list", "range_step", "range_num"}


class Sweep(_Strict):
    """One swept axis. `inner` nests another sweep inside it (outer x inner, the inner axis
    changing fastest); `fixed` holds other setpoints for this sweep; durations given here
    override the defaults for this sweep and its inner sweeps; `repeats` runs the whole sweep
    (with its inner sweeps) that many times in a row."""
    axis: Literal["frequency_hz", "vpp_v", "bias_v", "accumulator_mpa", "load_kg"]
    values: Values
    inner: "Sweep | None" = None
    fixed: Fixed | None = None
    settle_s: Seconds | None = None
    measure_s: PosSeconds | None = None
    ramp_s: Seconds | None = None
    repeats: Annotated[int, Field(ge=1, le=1000)] = 1
    label: str | None = None

    def value_count(self) -> int:
        v = self.values
        if isinstance(v, list):
            return len(v)
        return v._count() if isinstance(v, LinearStep) else v.num

    def step_count(self) -> int:
        """Steps this sweep makes with its inner sweeps (counted, not expanded)."""
        inner = self.inner.step_count() if self.inner is not None else 1
        return self.repeats * self.value_count() * inner

    def value_list(self) -> list[float]:
        v = self.values
        return [float(x) for x in v] if isinstance(v, list) else v.values()

    @model_validator(mode="after")
    def _check(self) -> "Sweep":
        axes, s = [], self
        while s is not None:
            if s.axis in axes:
                raise ValueError(f"axis {s.axis} is swept twice in one nest")
            if s.fixed is not None and getattr(s.fixed, s.axis) is not None:
                raise ValueError(f"fixed.{s.axis} is also the swept axis")
            axes.append(s.axis)
            s = s.inner
        return self


Sweep.model_rebuild()


class Protocol(_Strict):
    """A whole protocol file."""
    name: Name
    description: str
    operator: str = ""
    rig: str | None = Field(default=None, description="rig file, relative to the protocol file")
    limits: Limits
    defaults: Defaults
    sweeps: Annotated[list[Sweep], Field(min_length=1)]
    repeats: Annotated[int, Field(ge=1, le=1000)] = 1
    residuals: Residuals = Residuals()

    _source: Path | None = PrivateAttr(default=None)
    _text: str | None = PrivateAttr(default=None)
    _nodes: Any = PrivateAttr(default=None)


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
        return self.accumulator_pa / MPA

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
class Step:
    """One step of a plan: settle (settle_s, counted from the start of the drive change; the
    drive is ramped during its first ramp_s, only when the drive changes), then measure."""
    index: int
    setpoints: Setpoints
    settle_s: float
    measure_s: float
    ramp_s: float
    prompts: tuple[Prompt, ...] = ()
    sweep: int = 0        # which top-level sweep made it
    repeat: int = 0       # which protocol repeat
    label: str = ""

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
        """Planned rig time: settle + measure (the ramp is part of the settle)."""
        return self.settle_s + self.measure_s

    def as_dict(self) -> dict[str, Any]:
        """Flat attributes (units in names) as stored on the step's group in a session file."""
        sp = self.setpoints
        return {
            "index": self.index, "frequency_hz": sp.frequency_hz, "vpp_v": sp.vpp_v,
            "bias_v": sp.bias_v, "accumulator_pa": sp.accumulator_pa, "load_kg": sp.load_kg,
            "settle_s": self.settle_s, "measure_s": self.measure_s, "ramp_s": self.ramp_s,
            "prompts": [p.text for p in self.prompts], "sweep": self.sweep,
            "repeat": self.repeat, "label": self.label,
        }

    def describe(self) -> str:
        sp = self.setpoints
        return (f"step {self.index} ({_g(sp.frequency_hz)} Hz, {_g(sp.vpp_v)} Vpp, bias "
                f"{_g(sp.bias_v)} V, accumulator {_g(sp.accumulator_mpa)} MPa, load "
                f"{_g(sp.load_kg)} kg)")


Loc = tuple[Union[str, int], ...]   # a place in the protocol, as pydantic writes it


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
    text: str | None = None          # the protocol file verbatim (for the session's /meta)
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
        return {"max_pressure_pa": lim.max_pressure_mpa * MPA,
                "max_coil_current_a": lim.max_coil_current_a, "max_vpp_v": lim.max_vpp_v,
                "min_frequency_hz": lim.min_frequency_hz,
                "max_frequency_hz": lim.max_frequency_hz, "max_load_kg": lim.max_load_kg}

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


# --------------------------------------------------------------------------------------------
# expansion

@dataclass
class _Ctx:
    """Values in force while walking a nest: axis -> (value, loc of where it came from)."""
    values: dict[str, tuple[float, tuple]] = field(default_factory=dict)
    durations: dict[str, tuple[float, tuple]] = field(default_factory=dict)


def _walk(sweep: Sweep, loc: tuple, ctx: _Ctx):
    vals = dict(ctx.values)
    durs = dict(ctx.durations)
    if sweep.fixed is not None:
        for ax in AXES:
            v = getattr(sweep.fixed, ax)
            if v is not None:
                vals[ax] = (float(v), loc + ("fixed", ax))
    for d in ("settle_s", "measure_s", "ramp_s"):
        v = getattr(sweep, d)
        if v is not None:
            durs[d] = (float(v), loc + (d,))
    values = sweep.value_list()
    for _rep in range(sweep.repeats):
        for i, x in enumerate(values):
            vloc = loc + ("values", i) if isinstance(sweep.values, list) else loc + ("values",)
            here = dict(vals)
            here[sweep.axis] = (x, vloc)
            if sweep.inner is None:
                yield here, durs, sweep.label or ""
            else:
                yield from _walk(sweep.inner, loc + ("inner",), _Ctx(here, durs))


def _points(protocol: Protocol):
    d = protocol.defaults
    base = _Ctx()
    for ax in AXES:
        v = getattr(d, ax)
        if v is not None:
            base.values[ax] = (float(v), ("defaults", ax))
    for dname in ("settle_s", "measure_s", "ramp_s"):
        base.durations[dname] = (float(getattr(d, dname)), ("defaults", dname))
    for rep in range(protocol.repeats):
        for si, sw in enumerate(protocol.sweeps):
            for vals, durs, label in _walk(sw, ("sweeps", si), base):
                yield rep, si, vals, durs, label


def _expand(protocol: Protocol) -> tuple[list[Step], list[StepOrigin], list[tuple[str, tuple, str]]]:
    """-> steps, where their setpoints come from, problems [(field, loc, message)]"""
    lim = protocol.limits
    steps: list[Step] = []
    origins: list[StepOrigin] = []
    problems: list[tuple[str, tuple, str]] = []
    prev: Setpoints | None = None
    seen_timing: set[tuple[tuple, tuple]] = set()
    d = protocol.defaults
    if d.ramp_s > d.settle_s:           # used after a drive-off prompt even where sweeps override
        problems.append(_ramp_problem("", ("defaults", "ramp_s"), ("defaults", "settle_s"),
                                      d.ramp_s, d.settle_s))
        seen_timing.add((("defaults", "ramp_s"), ("defaults", "settle_s")))
    for rep, si, vals, durs, label in _points(protocol):
        idx = len(steps)
        if idx >= MAX_STEPS:
            problems.append(("sweeps", ("sweeps",), f"the protocol expands to more than {MAX_STEPS} steps"))
            break
        missing = [ax for ax in ("frequency_hz", "vpp_v", "accumulator_mpa") if ax not in vals]
        if missing:
            for ax in missing:
                problems.append((f"defaults.{ax}", ("defaults",),
                                 f"step {idx} has no {ax}: give defaults.{ax}, a sweep's fixed.{ax} "
                                 f"or sweep it"))
            if len(problems) > 20:
                break
            continue
        f_hz, f_loc = vals["frequency_hz"]
        vpp, vpp_loc = vals["vpp_v"]
        if "bias_v" in vals:
            bias, bias_loc = vals["bias_v"]
        else:
            bias, bias_loc = vpp / 2.0, vpp_loc
        acc_mpa, acc_loc = vals["accumulator_mpa"]
        load, load_loc = vals.get("load_kg", (0.0, ("defaults", "load_kg")))
        sp = Setpoints(frequency_hz=f_hz, vpp_v=vpp, bias_v=_tidy(bias),
                       accumulator_pa=_tidy(acc_mpa * MPA), load_kg=load)
        (ramp, ramp_loc), (settle, settle_loc) = durs["ramp_s"], durs["settle_s"]
        # limits (the messages are made only for a step that breaks one: plans are up to MAX_STEPS long)
        if (vpp > lim.max_vpp_v or not lim.min_frequency_hz <= f_hz <= lim.max_frequency_hz
                or not 0 < acc_mpa <= lim.max_pressure_mpa or not 0 <= load <= lim.max_load_kg
                or vpp < 0 or f_hz < 0 or ramp > settle):
            desc = (f"step {idx} ({_g(f_hz)} Hz, {_g(vpp)} Vpp, bias {_g(bias)} V, "
                    f"accumulator {_g(acc_mpa)} MPa, load {_g(load)} kg)")
            checks = [
                (vpp > lim.max_vpp_v, "vpp_v", vpp_loc,
                 f"{_g(vpp)} V is above limits.max_vpp_v = {_g(lim.max_vpp_v)} V"),
                (f_hz > lim.max_frequency_hz, "frequency_hz", f_loc,
                 f"{_g(f_hz)} Hz is above limits.max_frequency_hz = {_g(lim.max_frequency_hz)} Hz"),
                (f_hz < lim.min_frequency_hz, "frequency_hz", f_loc,
                 f"{_g(f_hz)} Hz is below limits.min_frequency_hz = {_g(lim.min_frequency_hz)} Hz"),
                (acc_mpa > lim.max_pressure_mpa, "accumulator_mpa", acc_loc,
                 f"{_g(acc_mpa)} MPa is above limits.max_pressure_mpa = {_g(lim.max_pressure_mpa)} MPa"),
                (load > lim.max_load_kg, "load_kg", load_loc,
                 f"{_g(load)} kg is above limits.max_load_kg = {_g(lim.max_load_kg)} kg"),
                (load < 0, "load_kg", load_loc, "a load mass cannot be negative"),
                (vpp < 0, "vpp_v", vpp_loc, "Vpp cannot be negative"),
                (f_hz < 0, "frequency_hz", f_loc, "a frequency cannot be negative"),
                (acc_mpa <= 0, "accumulator_mpa", acc_loc, "the accumulator pressure must be above 0 MPa"),
            ]
            for bad, name, loc, msg in checks:
                if bad:
                    problems.append((_field(loc) or name, loc, f"{desc}: {name} = {msg}"))
            if ramp > settle and (ramp_loc, settle_loc) not in seen_timing:
                seen_timing.add((ramp_loc, settle_loc))
                problems.append(_ramp_problem(desc + ": ", ramp_loc, settle_loc, ramp, settle))
            if len(problems) > 20:
                break
        # prompts: whenever the load or the accumulator differs from the previous step
        prompts: list[Prompt] = []
        if prev is None or sp.accumulator_pa != prev.accumulator_pa:
            verb = "Charge" if prev is None or sp.accumulator_pa > prev.accumulator_pa else "Bleed"
            prompts.append(Prompt("accumulator", "accumulator_pa", sp.accumulator_pa,
                                  f"{verb} the accumulator to {_g(acc_mpa)} MPa"))
        if prev is None or sp.load_kg != prev.load_kg:
            text = (f"Set the load mass to {_g(load)} kg" if load > 0
                    else "Remove the load mass (free load, 0 kg)")
            prompts.append(Prompt("load", "load_kg", sp.load_kg, text))
        ramp = durs["ramp_s"][0] if (prev is None or sp.drive() != prev.drive()) else 0.0
        steps.append(Step(index=idx, setpoints=sp, settle_s=durs["settle_s"][0],
                          measure_s=durs["measure_s"][0], ramp_s=ramp, prompts=tuple(prompts),
                          sweep=si, repeat=rep, label=label))
        origins.append(StepOrigin(f_loc, vpp_loc, bias_loc, acc_loc, load_loc))
        prev = sp
    return steps, origins, problems


def _ramp_problem(where: str, ramp_loc: tuple, settle_loc: tuple, ramp: float,
                  settle: float) -> tuple[str, tuple, str]:
    """A ramp longer than the settle it runs in: (field, loc, message). The error points at
    whichever of the two was set nearer the step (a sweep's over the defaults, an inner sweep's
    over an outer one's); the message names both."""
    loc = ramp_loc if len(ramp_loc) >= len(settle_loc) else settle_loc
    return (_field(loc), loc,
            f"{where}ramp_s = {_g(ramp)} s ({_field(ramp_loc)}) is longer than settle_s = "
            f"{_g(settle)} s ({_field(settle_loc)}): the drive ramp runs inside the settle time "
            f"(settle_s counts from the start of the drive change), so ramp_s must be between 0 "
            f"and settle_s = {_g(settle)} s")


def expand(protocol: Protocol, *, allow_long: bool = False) -> Plan:
    """Expand a validated protocol into a plan, checking every step against the protocol's
    limits. The steps are counted first (more than MAX_STEPS: refused before any is made); a
    plan of more than MAX_PLAN_S of rig time is refused unless `allow_long`. Raises
    ProtocolError naming the step and the limit (and the file and line when known)."""
    src = protocol._source
    fname = str(src) if src else None
    n = protocol.repeats * sum(sw.step_count() for sw in protocol.sweeps)
    if n > MAX_STEPS:
        raise ProtocolError([ErrorItem(fname, _line_for(protocol._nodes, ("sweeps",)), "sweeps",
                                       f"the protocol expands to {n} steps: more than "
                                       f"{MAX_STEPS} steps are not allowed")])
    steps, origins, problems = _expand(protocol)
    if problems:
        raise ProtocolError([ErrorItem(fname, _line_for(protocol._nodes, loc), fld, msg)
                             for fld, loc, msg in problems])
    plan = Plan(protocol=protocol, steps=tuple(steps), source=src, text=protocol._text,
                origins=tuple(origins))
    if plan.total_s > MAX_PLAN_S and not allow_long:
        raise ProtocolError([ErrorItem(
            fname, _line_for(protocol._nodes, ("sweeps",)), "sweeps",
            f"the plan takes {plan.total_s / 3600:.4g} h of rig time ({len(plan)} steps of settle "
            f"+ measure): a protocol longer than {MAX_PLAN_S / 3600:g} h needs --allow-long "
            f"(rig check --allow-long, rig run --allow-long)")])
    return plan


# --------------------------------------------------------------------------------------------
# loading

def _validate(text: str, source: str | Path | None) -> Protocol:
    """The protocol model of YAML text: read strictly, then the schema. Raises ProtocolError."""
    fname = str(source) if source is not None else None
    try:
        doc = yamlsafe.load_text(text, max_bytes=MAX_FILE_BYTES)
    except yamlsafe.YamlInputError as e:
        raise ProtocolError([ErrorItem(fname, e.line, e.field, e.message)]) from None
    if not isinstance(doc.data, dict):
        raise ProtocolError([ErrorItem(fname, 1, "", "a protocol must be a mapping of keys "
                                       "(name, description, limits, defaults, sweeps, ...)")])
    try:
        protocol = Protocol.model_validate(doc.data)
    except ValidationError as e:
        raise ProtocolError([_pydantic_item(err, doc.root, fname) for err in e.errors()]) from None
    protocol._source = Path(source) if source is not None else None
    protocol._text = text
    protocol._nodes = doc.root
    return protocol


def parse(text: str, source: str | Path | None = None, *, allow_long: bool = False) -> Plan:
    """Validate and expand protocol YAML text. Raises ProtocolError."""
    return expand(_validate(text, source), allow_long=allow_long)


def _read(p: Path) -> str:
    try:
        return yamlsafe.read_text(p, MAX_FILE_BYTES)
    except OSError as e:
        raise ProtocolError([ErrorItem(str(p), None, "", f"cannot read: {e.strerror or e}")]) from None
    except yamlsafe.YamlInputError as e:
        raise ProtocolError([ErrorItem(str(p), e.line, e.field, e.message)]) from None


def load(path: str | Path, *, allow_long: bool = False) -> Plan:
    """Read, validate and expand a protocol file (a path, or the name of a shipped protocol:
    see resolve), checking it against its own limits. Raises ProtocolError."""
    p = resolve(path)
    return parse(_read(p), p, allow_long=allow_long)


# --------------------------------------------------------------------------------------------
# the rig's limits

@dataclass(frozen=True)
class RigPlan:
    """A plan checked against the limits in force on a rig: the stricter of the protocol's and
    the rig file's, each step inside them. What `rig check` prints and `rig run` runs."""
    plan: Plan
    config: "RigConfig"
    rig_text: str
    rig_path: Path
    limits: "LimitsInForce"


def load_on_rig(path: str | Path, rig_file: str | Path | None = None, *,
                allow_long: bool = False) -> RigPlan:
    """The one check of a protocol against a rig, for `rig check` and `rig run` alike: load the
    protocol (as `load`), read the rig file (`rig_file`, else the protocol's `rig`, else the
    built-in simulated rig), take the limits in force (rig.run.runner.effective_limits: the stricter
    of each) and check every step against them. Raises ProtocolError (the protocol, or a step
    outside the limits in force: the protocol's file, line and field) or
    drivers.rigfile.RigFileError (the rig file, or the parameter file its simulation names)."""
    from drivers.rigfile import RigFileError, load_rig
    from model.params import ParameterError, load_params
    from rig.run.runner import effective_limits
    plan = load(path, allow_long=allow_long)
    config, rig_text, rig_path = load_rig(Path(rig_file) if rig_file else plan.rig_file)
    sim = config.simulation
    if config.simulated and sim is not None and (sim.params or sim.set):
        try:       # the simulated plant's parameter file, read now as the rig will read it
            load_params(sim.params, tuple(sim.set))
        except ParameterError as e:
            raise RigFileError(f"{rig_path}: simulation parameters: {e}") from None
    limits = effective_limits(plan, config)
    check_limits(plan, limits, rig_path)
    return RigPlan(plan=plan, config=config, rig_text=rig_text, rig_path=rig_path, limits=limits)


def check_limits(plan: Plan, limits: "LimitsInForce", rig_path: str | Path | None = None) -> None:
    """Every step against the limits in force (SI, as rig.run.runner.Limits holds them): the drive
    amplitude, the frequency range, the accumulator pressure, the load mass and the generator's
    output window |bias| + Vpp/2. Raises ProtocolError, one line per problem (at most 20), each
    at the protocol's file, line and field where the setpoint was given."""
    rig = f"the rig file {rig_path}" if rig_path is not None else "the rig file"
    src = limits.source

    def who(name: str) -> str:      # "(rig), set by the rig file ...", as Limits.describe tags it
        tag = src.get(name, "")
        by = {"protocol": "the protocol's limits", "rig": rig,
              "both": f"the protocol and {rig}"}.get(tag, "the limits in force")
        return f"({tag}), set by {by}" if tag else f"set by {by}"

    fname = str(plan.source) if plan.source is not None else None
    nodes = plan.protocol._nodes
    items: list[ErrorItem] = []
    for step, org in zip(plan.steps, plan.origins):
        sp = step.setpoints
        peak = abs(sp.bias_v) + sp.vpp_v / 2
        acc_mpa, max_mpa = sp.accumulator_pa / MPA, limits.max_pressure_pa / MPA
        checks = (
            (sp.vpp_v > limits.max_vpp_v, org.vpp_v,
             f"vpp_v = {_g(sp.vpp_v)} V is above max_vpp_v = {_g(limits.max_vpp_v)} V "
             f"{who('max_vpp_v')}"),
            (sp.frequency_hz > limits.max_frequency_hz, org.frequency_hz,
             f"frequency_hz = {_g(sp.frequency_hz)} Hz is above max_frequency_hz = "
             f"{_g(limits.max_frequency_hz)} Hz {who('max_frequency_hz')}"),
            (sp.frequency_hz < limits.min_frequency_hz, org.frequency_hz,
             f"frequency_hz = {_g(sp.frequency_hz)} Hz is below min_frequency_hz = "
             f"{_g(limits.min_frequency_hz)} Hz {who('min_frequency_hz')}"),
            (acc_mpa > max_mpa, org.accumulator_mpa,
             f"accumulator_mpa = {_g(acc_mpa)} MPa is above max_pressure_mpa = {_g(max_mpa)} MPa "
             f"{who('max_pressure_pa')}"),
            (sp.load_kg > limits.max_load_kg, org.load_kg,
             f"load_kg = {_g(sp.load_kg)} kg is above max_load_kg = {_g(limits.max_load_kg)} kg "
             f"{who('max_load_kg')}"),
            (peak > limits.max_output_v + 1e-12, org.bias_v,      # as rig.run.runner.check_plan
             f"|bias| + Vpp/2 = {_g(peak)} V is beyond the generator's output window "
             f"+-{_g(limits.max_output_v)} V (generator.max_output_v of {rig})"),
        )
        for bad, loc, msg in checks:
            if bad:
                items.append(ErrorItem(fname, _line_for(nodes, loc), _field(loc),
                                       f"{step.describe()}: {msg}"))
        if len(items) >= 20:
            break
    if items:
        raise ProtocolError(items)


def shipped_dir() -> Path:
    """The directory of the protocols shipped with the package."""
    try:
        from importlib.resources import files
        d = Path(str(files("protocols")))
        if d.is_dir() and any(d.glob("*.yaml")):
            return d
    except Exception:  # noqa: BLE001 - not installed as a package: fall back to the source tree
        pass
    return Path(__file__).resolve().parents[2] / "protocols"


def shipped() -> list[Path]:
    """The shipped protocol files, sorted by name."""
    return sorted(shipped_dir().glob("*.yaml"))


def resolve(name: str | Path) -> Path:
    """A protocol file to load: `name` itself if it is a file; otherwise, if it is a bare name
    (or protocols/NAME), the shipped protocol of that name (with or without `.yaml`)."""
    p = Path(name)
    if p.is_file():
        return p
    parts = p.parts
    if len(parts) == 1 or (len(parts) == 2 and parts[0] == "protocols"):
        stem = parts[-1]
        if stem not in (".", "..") and "\\" not in stem:
            d = shipped_dir()
            for cand in (stem, stem + ".yaml", stem + ".yml"):
                q = d / cand
                if q.is_file():
                    return q
    names = ", ".join(q.name for q in shipped()) or "none"
    raise ProtocolError([ErrorItem(str(name), None, "",
                                   f"no such protocol file, and no shipped protocol of that name "
                                   f"(shipped: {names})")])


# --------------------------------------------------------------------------------------------
# error helpers

def _tidy(x: float) -> float:
    """Round away binary noise (0.30000000000000004 -> 0.3)."""
    return float(f"{x:.12g}")


def _g(x: float) -> str:
    return f"{x:g}"


def _field(loc: tuple) -> str:
    out = ""
    for item in loc:
        if isinstance(item, int):
            out += f"[{item}]"
        elif item in _TAGS:
            continue
        else:
            out += ("." if out else "") + str(item)
    return out


def _line_for(root: Any, loc: tuple) -> int | None:
    """The YAML line (1-based) of the deepest node a pydantic/our location reaches."""
    return yamlsafe.line_of(root, loc)


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The schema model a location points into (for listing the allowed keys)."""
    cls: Any = Protocol
    tag_cls = {"range_step": LinearStep, "range_num": CountRange}
    for item in loc:
        if isinstance(item, int):
            continue
        if item in tag_cls:
            cls = tag_cls[item]
            continue
        if item in _TAGS:
            continue
        if not (isinstance(cls, type) and issubclass(cls, BaseModel)) or item not in cls.model_fields:
            return None
        cls = _inner_model(cls.model_fields[item].annotation)
    return cls if isinstance(cls, type) and issubclass(cls, BaseModel) else None


def _inner_model(ann: Any) -> Any:
    if isinstance(ann, str):
        ann = {"Sweep | None": Sweep}.get(ann, None)
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in typing.get_args(ann):
        m = _inner_model(a)
        if m is not None:
            return m
    return None


def _pydantic_item(err: dict, root: Any, fname: str | None) -> ErrorItem:
    loc = tuple(err.get("loc", ()))
    kind = err.get("type", "")
    fld = _field(loc)
    line = _line_for(root, loc)
    inp = err.get("input")
    if kind == "extra_forbidden":
        model = _model_at(loc[:-1])
        key = str(loc[-1]) if loc else "?"
        allowed = list(model.model_fields) if model is not None else []
        msg = f"unknown key '{key}'"
        close = difflib.get_close_matches(key, allowed, n=1)
        if close:
            msg += f" (did you mean '{close[0]}'?)"
        if allowed:
            msg += "; allowed here: " + ", ".join(allowed)
        return ErrorItem(fname, line, fld, msg)
    if kind == "missing":
        return ErrorItem(fname, line, fld, "required, but missing")
    msg = err.get("msg", "invalid")
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    if kind not in ("missing",) and not isinstance(inp, (dict, list)):
        msg += f" (got {inp!r})"
        if isinstance(inp, str) and re.fullmatch(r"[-+]?\d+(\.\d*)?[eE][-+]?\d+", inp.strip()):
            msg += "; YAML reads 1e3 as text: write 1.0e+3 or 1000"
    if kind in ("float_type", "int_type", "bool_type", "string_type") or kind.endswith("_parsing"):
        msg += f"; expected {_expected(kind)}"
    return ErrorItem(fname, line, fld, msg)


def _expected(kind: str) -> str:
    if kind.startswith("float"):
        return "a number"
    if kind.startswith("int"):
        return "a whole number"
    if kind.startswith("bool"):
        return "true or false"
    if kind.startswith("string"):
        return "text"
    return "another type"
