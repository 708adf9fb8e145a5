"""The protocol file's schema: the strict pydantic models a protocol YAML is validated against,
the bounds on it (MAX_STEPS, MAX_DURATION_S, ...), and ProtocolError with the helpers that say
where in the file (line, field) a problem is. Loading is rig.protocol.load's; the expansion into
steps is rig.protocol.expand's.
"""

from __future__ import annotations

from collections.abc import Mapping

import difflib
import math
import re
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal, TypeVar, Union

from pydantic import BaseModel, ConfigDict, Discriminator, Field, PrivateAttr, Tag, model_validator

from model import yamlsafe
from rig.protocol.suspend_schema import Suspend

if TYPE_CHECKING:
    from yaml.nodes import Node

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
#: the default band of the flow error, % of the model flow (justified in rig/run/verdict.py's
#: docstring, which judges a step by it)
DEFAULT_FLOW_BAND_PCT = 25.0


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
        return (
            f"{where}: {self.field}: {self.message}" if self.field else f"{where}: {self.message}"
        )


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
#: `settle: auto`'s tolerance on the measured flow's cycle-to-cycle drift, % (default 0.5)
TolerancePct = Annotated[float, Field(gt=0, le=100)]
SETTLE_TOLERANCE_PCT = 0.5


class _SettleBounds(typing.Protocol):
    @property
    def settle_min_s(self) -> float | None: ...
    @property
    def settle_max_s(self) -> float | None: ...


_M = TypeVar("_M", bound=_SettleBounds)


def _settle_bounds(m: _M) -> _M:
    lo, hi = m.settle_min_s, m.settle_max_s
    if lo is not None and hi is not None and lo > hi:
        raise ValueError(f"settle_min_s = {lo:g} s must not be above settle_max_s = {hi:g} s")
    return m


class ProtocolLimits(_Strict):
    """The protocol's `limits:`, in force for the whole protocol (beside the rig file's
    RigLimits: rig.protocol.limits). Every step is checked against them when the protocol is
    loaded; the runner also checks the measurements against them on every sample."""

    max_pressure_mpa: Pos = Field(description="highest pressure anywhere in the circuit, MPa")
    max_coil_current_a: Pos = Field(description="highest coil current, A (checked while running)")
    max_vpp_v: Pos = Field(description="highest drive amplitude, V peak-to-peak")
    min_frequency_hz: NonNeg = Field(description="lowest drive frequency, Hz")
    max_frequency_hz: Pos = Field(description="highest drive frequency, Hz")
    max_load_kg: NonNeg = Field(description="heaviest load mass, kg")

    @model_validator(mode="after")
    def _range(self) -> "ProtocolLimits":
        if self.min_frequency_hz > self.max_frequency_hz:
            raise ValueError("min_frequency_hz must not be above max_frequency_hz")
        return self


#: an E_n limit (|E_n| = 1: the model and the measurement just agree within their uncertainties)
EnLimit = Annotated[float, Field(gt=0, le=100)]


class ResidualBand(_Strict):
    """Residual limits (measured - model). Absent entries are not checked."""

    flow_error_pct: Pos | None = Field(
        default=None, description="|flow error| of a step, % of the model flow"
    )
    pressure_rms_mpa: Pos | None = Field(
        default=None, description="RMS pressure residual over a window, any pressure channel, MPa"
    )
    coil_current_rms_a: Pos | None = Field(
        default=None, description="RMS coil-current residual over a window, A"
    )
    en: EnLimit | None = Field(
        default=None,
        description="|E_n| of a window's residual mean (rig.live.window_en): its mean over "
        "sqrt(U_meas^2 + U_model^2), k = 2; the channels the model's uncertainty covers",
    )


class VerdictBand(_Strict):
    """The twin's verdict (rig.run.verdict): a step outside it is flagged and the session ends
    completed_model_disagrees. null: the verdict is not counted."""

    flow_error_pct: Pos | None = Field(
        default=DEFAULT_FLOW_BAND_PCT,
        description="|measured - model flow| of a step, % of the model flow (of 0.02 L/min at "
        "least); the default is justified in rig/run/verdict.py",
    )
    criterion: Literal["band", "en"] = Field(
        default="band",
        description="en: a step is outside when |E_n| > 1 (rig.run.verdict.agreement), the band "
        "judging only a step without an E_n (no U_meas or U_model)",
    )


class Residuals(_Strict):
    """The live twin's residual bands: leaving `warn` prints a warning; leaving `abort` trips the
    rig like an over-pressure (a residual-driven interlock). Windows are whole pump cycles of the
    measure phase."""

    window_cycles: Annotated[int, Field(ge=1, le=10_000)] = 10
    drive: Literal["voltage", "current"] = Field(
        default="voltage",
        description="what drives the twin: the generator's settings or the measured coil current",
    )
    warn: ResidualBand = ResidualBand()
    abort: ResidualBand = ResidualBand()
    verdict: VerdictBand = VerdictBand()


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
    settle: Literal["fixed", "auto"] = Field(
        default="fixed",
        description="auto: leave settling once the measured flow is steady (settle_tolerance_pct), "
        "between settle_min_s and settle_max_s",
    )
    settle_tolerance_pct: TolerancePct = SETTLE_TOLERANCE_PCT
    settle_min_s: Seconds | None = Field(default=None, description="default: the ramp + 4 cycles")
    settle_max_s: Seconds | None = Field(default=None, description="default: settle_s")
    suspend: Suspend | None = Field(
        default=None,
        description="suspenders (rig.protocol.suspend_schema); none: the operator's only",
    )

    @model_validator(mode="after")
    def _settle(self) -> "Defaults":
        return _settle_bounds(self)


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
        return [
            _tidy(self.start + (self.stop - self.start) * i / (self.num - 1))
            for i in range(self.num)
        ]


def _values_kind(v: object) -> str | None:
    if isinstance(v, (list, tuple)):
        return "list"
    if isinstance(v, dict):
        return "range_step" if "step" in v else "range_num"
    if isinstance(v, (LinearStep, CountRange)):
        return "range_step" if isinstance(v, LinearStep) else "range_num"
    return None


VALUES_FORMS = (
    "a list of numbers, {start, stop, step} or {start, stop, num} (add log: true for log spacing)"
)

Values = Annotated[
    Union[
        Annotated[Annotated[list[float], Field(min_length=1, max_length=MAX_STEPS)], Tag("list")],
        Annotated[LinearStep, Tag("range_step")],
        Annotated[CountRange, Tag("range_num")],
    ],
    Discriminator(
        _values_kind,
        custom_error_type="values_form",
        custom_error_message=f"values must be {VALUES_FORMS}",
    ),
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
    settle: Literal["fixed", "auto"] | None = None
    settle_tolerance_pct: TolerancePct | None = None
    settle_min_s: Seconds | None = None
    settle_max_s: Seconds | None = None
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
        axes: list[str] = []
        s: Sweep | None = self
        while s is not None:
            if s.axis in axes:
                raise ValueError(f"axis {s.axis} is swept twice in one nest")
            if s.fixed is not None and getattr(s.fixed, s.axis) is not None:
                raise ValueError(f"fixed.{s.axis} is also the swept axis")
            axes.append(s.axis)
            s = s.inner
        return _settle_bounds(self)


Sweep.model_rebuild()


class Protocol(_Strict):
    """A whole protocol file."""

    name: Name
    description: str
    operator: str = ""
    rig: str | None = Field(default=None, description="rig file, relative to the protocol file")
    limits: ProtocolLimits
    defaults: Defaults
    sweeps: Annotated[list[Sweep], Field(min_length=1)]
    repeats: Annotated[int, Field(ge=1, le=1000)] = 1
    residuals: Residuals = Residuals()

    _source: Path | None = PrivateAttr(default=None)
    _text: str | None = PrivateAttr(default=None)
    _nodes: Node | None = PrivateAttr(default=None)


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


def _line_for(root: Node | None, loc: tuple) -> int | None:
    """The YAML line (1-based) of the deepest node a pydantic/our location reaches."""
    return yamlsafe.line_of(root, loc)


def _model_at(loc: tuple) -> type[BaseModel] | None:
    """The schema model a location points into (for listing the allowed keys)."""
    cls: object = Protocol
    tag_cls = {"range_step": LinearStep, "range_num": CountRange}
    for item in loc:
        if isinstance(item, int):
            continue
        if item in tag_cls:
            cls = tag_cls[item]
            continue
        if item in _TAGS:
            continue
        if (
            not (isinstance(cls, type) and issubclass(cls, BaseModel))
            or item not in cls.model_fields
        ):
            return None
        cls = _inner_model(cls.model_fields[item].annotation)
    return cls if isinstance(cls, type) and issubclass(cls, BaseModel) else None


def _inner_model(ann: object) -> type[BaseModel] | None:
    if isinstance(ann, str):
        ann = {"Sweep | None": Sweep}.get(ann, None)
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in typing.get_args(ann):
        m = _inner_model(a)
        if m is not None:
            return m
    return None


def _pydantic_item(err: Mapping[str, Any], root: Node | None, fname: str | None) -> ErrorItem:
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
        msg = msg[len("Value error, ") :]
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
