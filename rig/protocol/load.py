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
`settle: auto` (rig.run.settle) ends the settle once the flow is steady, between `settle_min_s`
and `settle_max_s` (the step's `settle_s`, which the durations count).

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

import contextlib

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from pydantic import ValidationError

from model import yamlsafe
from model.units import MPA_TO_PA
from rig.protocol.expand import expand
from rig.protocol.limits import LimitsInForce, effective_limits
from rig.protocol.plan import Plan, Prompt, Setpoints, Step, StepOrigin
from rig.protocol.schema import (
    AXES,
    MAX_DURATION_S,
    MAX_FILE_BYTES,
    MAX_PLAN_S,
    MAX_STEPS,
    VALUES_FORMS,
    CountRange,
    Defaults,
    ErrorItem,
    Fixed,
    ProtocolLimits,
    LinearStep,
    Protocol,
    ProtocolError,
    ResidualBand,
    Residuals,
    Sweep,
    _field,
    _g,
    _line_for,
    _pydantic_item,
)

if TYPE_CHECKING:
    from drivers.bench.rigfile import RigConfig

__all__ = [
    "ProtocolError",
    "Protocol",
    "ProtocolLimits",
    "Defaults",
    "Sweep",
    "Setpoints",
    "Prompt",
    "Step",
    "Plan",
    "RigPlan",
    "load",
    "load_on_rig",
    "check_limits",
    "parse",
    "expand",
    "resolve",
    "shipped",
    "AXES",
    "MAX_STEPS",
    "MAX_DURATION_S",
    "MAX_PLAN_S",
    # the schema's and the plan's other names, from rig.protocol.schema and rig.protocol.plan
    "ErrorItem",
    "Fixed",
    "LinearStep",
    "CountRange",
    "Residuals",
    "ResidualBand",
    "StepOrigin",
    "VALUES_FORMS",
    "MAX_FILE_BYTES",
]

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
        raise ProtocolError(
            [
                ErrorItem(
                    fname,
                    1,
                    "",
                    "a protocol must be a mapping of keys "
                    "(name, description, limits, defaults, sweeps, ...)",
                )
            ]
        )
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
        raise ProtocolError(
            [ErrorItem(str(p), None, "", f"cannot read: {e.strerror or e}")]
        ) from None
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
    travel: tuple = ()  # each step's StepTravel (rig.protocol.stroke): what it needs of the stroke


def load_on_rig(
    path: str | Path,
    rig_file: str | Path | None = None,
    *,
    allow_long: bool = False,
    before_model: Callable[[], None] | None = None,
) -> RigPlan:
    """The one check of a protocol against a rig, for `rig check` and `rig run` alike: load the
    protocol (as `load`), read the rig file (`rig_file`, else the protocol's `rig`, else the
    built-in simulated rig), take the limits in force (rig.protocol.limits.effective_limits: the
    stricter of each) and check every step against them. Raises ProtocolError (the protocol, or a step
    outside the limits in force: the protocol's file, line and field) or
    drivers.bench.rigfile.RigFileError (the rig file, or the parameter file its simulation names).
    `before_model` is called once every other check has passed, before the stroke check runs the
    model (the CLI compiles it there: a typo is refused without waiting for a compile)."""
    from drivers.bench.rigfile import RigFileError, load_rig
    from model.params import ParameterError, load_params

    plan = load(path, allow_long=allow_long)
    config, rig_text, rig_path = load_rig(Path(rig_file) if rig_file else plan.rig_file)
    sim = config.simulation
    if config.simulated and sim is not None and (sim.params or sim.set):
        try:  # the simulated plant's parameter file, read now as the rig will read it
            load_params(sim.params, tuple(sim.set))
        except ParameterError as e:
            raise RigFileError(f"{rig_path}: simulation parameters: {e}") from None
    limits = effective_limits(plan, config)
    check_limits(plan, limits, rig_path)
    from rig.protocol.stroke import check_stroke

    if before_model is not None:
        before_model()
    travel = check_stroke(plan, config, rig_path)  # every step fits in the cylinder's stroke
    return RigPlan(
        plan=plan, config=config, rig_text=rig_text, rig_path=rig_path, limits=limits, travel=travel
    )


def _namer(limits: "LimitsInForce", rig: str) -> Callable[[str], str]:
    """who(name): "(rig), set by the rig file ...", which of the limits sets one, as
    LimitsInForce.describe tags it."""
    src = limits.source

    def who(name: str) -> str:
        tag = src.get(name, "")
        by = {
            "protocol": "the protocol's limits",
            "rig": rig,
            "both": f"the protocol and {rig}",
        }.get(tag, "the limits in force")
        return f"({tag}), set by {by}" if tag else f"set by {by}"

    return who


def _step_checks(
    sp: Setpoints, org: StepOrigin, limits: "LimitsInForce", who: Callable[[str], str], rig: str
) -> tuple[tuple[bool, tuple, str], ...]:
    """One step's checks against the limits in force: (broken, loc, message) each."""
    peak = abs(sp.bias_v) + sp.vpp_v / 2
    acc_mpa, max_mpa = sp.accumulator_pa / MPA_TO_PA, limits.max_pressure_pa / MPA_TO_PA
    return (
        (
            sp.vpp_v > limits.max_vpp_v,
            org.vpp_v,
            f"vpp_v = {_g(sp.vpp_v)} V is above max_vpp_v = {_g(limits.max_vpp_v)} V "
            f"{who('max_vpp_v')}",
        ),
        (
            sp.frequency_hz > limits.max_frequency_hz,
            org.frequency_hz,
            f"frequency_hz = {_g(sp.frequency_hz)} Hz is above max_frequency_hz = "
            f"{_g(limits.max_frequency_hz)} Hz {who('max_frequency_hz')}",
        ),
        (
            sp.frequency_hz < limits.min_frequency_hz,
            org.frequency_hz,
            f"frequency_hz = {_g(sp.frequency_hz)} Hz is below min_frequency_hz = "
            f"{_g(limits.min_frequency_hz)} Hz {who('min_frequency_hz')}",
        ),
        (
            acc_mpa > max_mpa,
            org.accumulator_mpa,
            f"accumulator_mpa = {_g(acc_mpa)} MPa is above max_pressure_mpa = {_g(max_mpa)} MPa "
            f"{who('max_pressure_pa')}",
        ),
        (
            sp.load_kg > limits.max_load_kg,
            org.load_kg,
            f"load_kg = {_g(sp.load_kg)} kg is above max_load_kg = {_g(limits.max_load_kg)} kg "
            f"{who('max_load_kg')}",
        ),
        (
            peak > limits.max_output_v + 1e-12,
            org.bias_v,  # as rig.protocol.limits.check_plan
            f"|bias| + Vpp/2 = {_g(peak)} V is beyond the generator's output window "
            f"+-{_g(limits.max_output_v)} V (generator.max_output_v of {rig})",
        ),
    )


def check_limits(plan: Plan, limits: "LimitsInForce", rig_path: str | Path | None = None) -> None:
    """Every step against the limits in force (SI, as rig.protocol.limits.LimitsInForce holds): the drive
    amplitude, the frequency range, the accumulator pressure, the load mass and the generator's
    output window |bias| + Vpp/2. Raises ProtocolError, one line per problem (at most 20), each
    at the protocol's file, line and field where the setpoint was given."""
    rig = f"the rig file {rig_path}" if rig_path is not None else "the rig file"
    who = _namer(limits, rig)
    fname = str(plan.source) if plan.source is not None else None
    nodes = plan.protocol._nodes
    items: list[ErrorItem] = []
    for step, org in zip(plan.steps, plan.origins):
        for bad, loc, msg in _step_checks(step.setpoints, org, limits, who, rig):
            if bad:
                items.append(
                    ErrorItem(
                        fname, _line_for(nodes, loc), _field(loc), f"{step.describe()}: {msg}"
                    )
                )
        if len(items) >= 20:
            break
    items += _suspend_items(plan, limits, fname)
    if items:
        raise ProtocolError(items)


def _suspend_items(plan: Plan, limits: "LimitsInForce", fname: str | None) -> list[ErrorItem]:
    """The suspend block's hold and silence against the limits in force."""
    from rig.protocol.suspend_schema import hold_problems

    sus = plan.protocol.defaults.suspend
    if sus is None:
        return []
    lim = limits
    bad = hold_problems(
        sus,
        lim.max_vpp_v,
        lim.min_frequency_hz,
        lim.max_frequency_hz,
        lim.max_output_v,
        lim.sensor_timeout_s,
    )
    out = []
    for name, msg in bad:
        loc = ("defaults", "suspend", name)
        out.append(ErrorItem(fname, _line_for(plan.protocol._nodes, loc), _field(loc), msg))
    return out


def shipped_dir() -> Path:
    """The directory of the protocols shipped with the package."""
    # not installed as a package: fall back to the source tree
    with contextlib.suppress(Exception):
        from importlib.resources import files

        d = Path(str(files("protocols")))
        if d.is_dir() and any(d.glob("*.yaml")):
            return d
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
    raise ProtocolError(
        [
            ErrorItem(
                str(name),
                None,
                "",
                f"no such protocol file, and no shipped protocol of that name (shipped: {names})",
            )
        ]
    )
