"""The expansion of a validated protocol into a plan: the sweeps walked (outer x inner, repeats),
each step's setpoints from the nearest place that sets them, every step checked against the
protocol's limits, the operator prompts wherever the load or the accumulator changes."""

from __future__ import annotations

from dataclasses import dataclass, field


from model.units import MPA_TO_PA
from rig.protocol.plan import Plan, Prompt, SettleAuto, Setpoints, Step, StepOrigin
from rig.protocol.schema import (
    AXES,
    MAX_PLAN_S,
    MAX_STEPS,
    ErrorItem,
    ProtocolLimits,
    Protocol,
    ProtocolError,
    Sweep,
    _field,
    _g,
    _line_for,
    _tidy,
)


# --------------------------------------------------------------------------------------------
# expansion


@dataclass
class _Ctx:
    """Values in force while walking a nest: axis -> (value, loc of where it came from)."""

    values: dict[str, tuple[float, tuple]] = field(default_factory=dict)
    durations: dict[str, tuple[float, tuple]] = field(default_factory=dict)


#: a step's timing keys, as the nearest place sets them (`settle`: 1.0 for auto, 0.0 fixed)
DURATIONS = (
    "settle_s",
    "measure_s",
    "ramp_s",
    "settle",
    "settle_tolerance_pct",
    "settle_min_s",
    "settle_max_s",
)


def _num(v: object) -> float:
    return float(v == "auto") if isinstance(v, str) else float(v)  # type: ignore[arg-type]


def _settle(
    durs: dict[str, tuple[float, tuple]], ramp: float, f_hz: float
) -> tuple[float, SettleAuto | None, Problem | None]:
    """A step's settle_s and its `settle: auto` bounds (None: fixed); a problem if the bounds
    in force contradict each other. settle_max_s defaults to settle_s, settle_min_s to the ramp
    + 4 pump cycles (at most settle_max_s)."""
    settle = durs["settle_s"][0]
    if durs["settle"][0] < 0.5:
        return settle, None, None
    hi, hi_loc = durs.get("settle_max_s", durs["settle_s"])
    cycles = 4.0 / f_hz if f_hz > 0 else 0.0
    lo, lo_loc = durs.get("settle_min_s", (min(ramp + cycles, hi), ()))
    tol = durs["settle_tolerance_pct"][0]
    problem = None
    if lo > hi:
        loc = lo_loc if len(lo_loc) >= len(hi_loc) else hi_loc
        problem = (
            _field(loc),
            loc,
            f"settle_min_s = {_g(lo)} s ({_field(lo_loc)}) is above settle_max_s = {_g(hi)} s "
            f"({_field(hi_loc)}): settle_min_s must be between 0 and {_g(hi)} s",
        )
    return hi, SettleAuto(tol, max(lo, ramp), hi), problem


def _walk(sweep: Sweep, loc: tuple, ctx: _Ctx):
    vals = dict(ctx.values)
    durs = dict(ctx.durations)
    if sweep.fixed is not None:
        for ax in AXES:
            v = getattr(sweep.fixed, ax)
            if v is not None:
                vals[ax] = (float(v), loc + ("fixed", ax))
    for d in DURATIONS:
        v = getattr(sweep, d)
        if v is not None:
            durs[d] = (_num(v), loc + (d,))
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
    for dname in DURATIONS:
        v = getattr(d, dname)
        if v is not None:
            base.durations[dname] = (_num(v), ("defaults", dname))
    for rep in range(protocol.repeats):
        for si, sw in enumerate(protocol.sweeps):
            for vals, durs, label in _walk(sw, ("sweeps", si), base):
                yield rep, si, vals, durs, label


Problem = tuple[str, tuple, str]  # (field, loc, message)


@dataclass(frozen=True)
class _Point:
    """One step's setpoints as the protocol gives them (the accumulator in MPa), with where each
    came from (its loc in the file)."""

    f_hz: float
    vpp: float
    bias: float
    acc_mpa: float
    load: float
    origin: StepOrigin

    @classmethod
    def of(cls, vals: dict[str, tuple[float, tuple]]) -> _Point:
        f_hz, f_loc = vals["frequency_hz"]
        vpp, vpp_loc = vals["vpp_v"]
        if "bias_v" in vals:
            bias, bias_loc = vals["bias_v"]
        else:
            bias, bias_loc = vpp / 2.0, vpp_loc
        acc_mpa, acc_loc = vals["accumulator_mpa"]
        load, load_loc = vals.get("load_kg", (0.0, ("defaults", "load_kg")))
        return cls(
            f_hz, vpp, bias, acc_mpa, load, StepOrigin(f_loc, vpp_loc, bias_loc, acc_loc, load_loc)
        )

    def setpoints(self) -> Setpoints:
        return Setpoints(
            frequency_hz=self.f_hz,
            vpp_v=self.vpp,
            bias_v=_tidy(self.bias),
            accumulator_pa=_tidy(self.acc_mpa * MPA_TO_PA),
            load_kg=self.load,
        )


def _breaks_a_limit(p: _Point, lim: ProtocolLimits, ramp: float, settle: float) -> bool:
    """Whether a step breaks any of the protocol's limits, or its ramp is longer than its settle
    (cheap: no message is made)."""
    return (
        p.vpp > lim.max_vpp_v
        or not lim.min_frequency_hz <= p.f_hz <= lim.max_frequency_hz
        or not 0 < p.acc_mpa <= lim.max_pressure_mpa
        or not 0 <= p.load <= lim.max_load_kg
        or p.vpp < 0
        or p.f_hz < 0
        or ramp > settle
    )


def _limit_checks(p: _Point, lim: ProtocolLimits) -> list[tuple[bool, str, tuple, str]]:
    """A step's checks against the protocol's limits: (broken, field, loc, message) each."""
    f_hz, vpp, acc_mpa, load, o = p.f_hz, p.vpp, p.acc_mpa, p.load, p.origin
    return [
        (
            vpp > lim.max_vpp_v,
            "vpp_v",
            o.vpp_v,
            f"{_g(vpp)} V is above limits.max_vpp_v = {_g(lim.max_vpp_v)} V",
        ),
        (
            f_hz > lim.max_frequency_hz,
            "frequency_hz",
            o.frequency_hz,
            f"{_g(f_hz)} Hz is above limits.max_frequency_hz = {_g(lim.max_frequency_hz)} Hz",
        ),
        (
            f_hz < lim.min_frequency_hz,
            "frequency_hz",
            o.frequency_hz,
            f"{_g(f_hz)} Hz is below limits.min_frequency_hz = {_g(lim.min_frequency_hz)} Hz",
        ),
        (
            acc_mpa > lim.max_pressure_mpa,
            "accumulator_mpa",
            o.accumulator_mpa,
            f"{_g(acc_mpa)} MPa is above limits.max_pressure_mpa = {_g(lim.max_pressure_mpa)} MPa",
        ),
        (
            load > lim.max_load_kg,
            "load_kg",
            o.load_kg,
            f"{_g(load)} kg is above limits.max_load_kg = {_g(lim.max_load_kg)} kg",
        ),
        (load < 0, "load_kg", o.load_kg, "a load mass cannot be negative"),
        (vpp < 0, "vpp_v", o.vpp_v, "Vpp cannot be negative"),
        (f_hz < 0, "frequency_hz", o.frequency_hz, "a frequency cannot be negative"),
        (
            acc_mpa <= 0,
            "accumulator_mpa",
            o.accumulator_mpa,
            "the accumulator pressure must be above 0 MPa",
        ),
    ]


def _limit_problems(
    idx: int,
    p: _Point,
    lim: ProtocolLimits,
    durs: dict[str, tuple[float, tuple]],
    seen_timing: set[tuple[tuple, tuple]],
) -> list[Problem] | None:
    """A step against the protocol's limits and its ramp against its settle (the messages are
    made only for a step that breaks one: plans are up to MAX_STEPS long); None: it breaks none."""
    (ramp, ramp_loc), (settle, settle_loc) = durs["ramp_s"], durs["settle_s"]
    if not _breaks_a_limit(p, lim, ramp, settle):
        return None
    desc = (
        f"step {idx} ({_g(p.f_hz)} Hz, {_g(p.vpp)} Vpp, bias {_g(p.bias)} V, "
        f"accumulator {_g(p.acc_mpa)} MPa, load {_g(p.load)} kg)"
    )
    problems = [
        (_field(loc) or name, loc, f"{desc}: {name} = {msg}")
        for bad, name, loc, msg in _limit_checks(p, lim)
        if bad
    ]
    if ramp > settle and (ramp_loc, settle_loc) not in seen_timing:
        seen_timing.add((ramp_loc, settle_loc))
        problems.append(_ramp_problem(desc + ": ", ramp_loc, settle_loc, ramp, settle))
    return problems


def _prompts(prev: Setpoints | None, sp: Setpoints, p: _Point) -> tuple[Prompt, ...]:
    """Whenever the load or the accumulator differs from the previous step."""
    prompts: list[Prompt] = []
    if prev is None or sp.accumulator_pa != prev.accumulator_pa:
        verb = "Charge" if prev is None or sp.accumulator_pa > prev.accumulator_pa else "Bleed"
        prompts.append(
            Prompt(
                "accumulator",
                "accumulator_pa",
                sp.accumulator_pa,
                f"{verb} the accumulator to {_g(p.acc_mpa)} MPa",
            )
        )
    if prev is None or sp.load_kg != prev.load_kg:
        text = (
            f"Set the load mass to {_g(p.load)} kg"
            if p.load > 0
            else "Remove the load mass (free load, 0 kg)"
        )
        prompts.append(Prompt("load", "load_kg", sp.load_kg, text))
    return tuple(prompts)


def _missing(idx: int, vals: dict[str, tuple[float, tuple]]) -> list[Problem]:
    return [
        (
            f"defaults.{ax}",
            ("defaults",),
            f"step {idx} has no {ax}: give defaults.{ax}, a sweep's fixed.{ax} or sweep it",
        )
        for ax in ("frequency_hz", "vpp_v", "accumulator_mpa")
        if ax not in vals
    ]


def _expand(protocol: Protocol) -> tuple[list[Step], list[StepOrigin], list[Problem]]:
    """-> steps, where their setpoints come from, problems [(field, loc, message)]"""
    steps: list[Step] = []
    origins: list[StepOrigin] = []
    problems: list[Problem] = []
    prev: Setpoints | None = None
    seen_timing: set[tuple[tuple, tuple]] = set()
    d = protocol.defaults
    if d.ramp_s > d.settle_s:  # used after a drive-off prompt even where sweeps override
        problems.append(
            _ramp_problem(
                "", ("defaults", "ramp_s"), ("defaults", "settle_s"), d.ramp_s, d.settle_s
            )
        )
        seen_timing.add((("defaults", "ramp_s"), ("defaults", "settle_s")))
    for rep, si, vals, durs, label in _points(protocol):
        idx = len(steps)
        if idx >= MAX_STEPS:
            problems.append(
                ("sweeps", ("sweeps",), f"the protocol expands to more than {MAX_STEPS} steps")
            )
            break
        missing = _missing(idx, vals)
        if missing:
            problems += missing
            if len(problems) > 20:
                break
            continue
        p = _Point.of(vals)
        sp = p.setpoints()
        found = _limit_problems(idx, p, protocol.limits, durs, seen_timing)
        if found is not None:
            problems += found
            if len(problems) > 20:
                break
        ramp = durs["ramp_s"][0] if (prev is None or sp.drive() != prev.drive()) else 0.0
        settle_s, auto, bad = _settle(durs, ramp, p.f_hz)
        if bad is not None and (bad[1], ()) not in seen_timing:
            seen_timing.add((bad[1], ()))
            problems.append(bad)
        steps.append(
            Step(
                index=idx,
                setpoints=sp,
                settle_s=settle_s,
                settle_auto=auto,
                measure_s=durs["measure_s"][0],
                ramp_s=ramp,
                prompts=_prompts(prev, sp, p),
                sweep=si,
                repeat=rep,
                label=label,
            )
        )
        origins.append(p.origin)
        prev = sp
    return steps, origins, problems


def _ramp_problem(
    where: str, ramp_loc: tuple, settle_loc: tuple, ramp: float, settle: float
) -> tuple[str, tuple, str]:
    """A ramp longer than the settle it runs in: (field, loc, message). The error points at
    whichever of the two was set nearer the step (a sweep's over the defaults, an inner sweep's
    over an outer one's); the message names both."""
    loc = ramp_loc if len(ramp_loc) >= len(settle_loc) else settle_loc
    return (
        _field(loc),
        loc,
        f"{where}ramp_s = {_g(ramp)} s ({_field(ramp_loc)}) is longer than settle_s = "
        f"{_g(settle)} s ({_field(settle_loc)}): the drive ramp runs inside the settle time "
        f"(settle_s counts from the start of the drive change), so ramp_s must be between 0 "
        f"and settle_s = {_g(settle)} s",
    )


def expand(protocol: Protocol, *, allow_long: bool = False) -> Plan:
    """Expand a validated protocol into a plan, checking every step against the protocol's
    limits. The steps are counted first (more than MAX_STEPS: refused before any is made); a
    plan of more than MAX_PLAN_S of rig time is refused unless `allow_long`. Raises
    ProtocolError naming the step and the limit (and the file and line when known)."""
    src = protocol._source
    fname = str(src) if src else None
    n = protocol.repeats * sum(sw.step_count() for sw in protocol.sweeps)
    if n > MAX_STEPS:
        raise ProtocolError(
            [
                ErrorItem(
                    fname,
                    _line_for(protocol._nodes, ("sweeps",)),
                    "sweeps",
                    f"the protocol expands to {n} steps: more than "
                    f"{MAX_STEPS} steps are not allowed",
                )
            ]
        )
    steps, origins, problems = _expand(protocol)
    if problems:
        raise ProtocolError(
            [
                ErrorItem(fname, _line_for(protocol._nodes, loc), fld, msg)
                for fld, loc, msg in problems
            ]
        )
    plan = Plan(
        protocol=protocol,
        steps=tuple(steps),
        source=src,
        text=protocol._text,
        origins=tuple(origins),
    )
    if plan.total_s > MAX_PLAN_S and not allow_long:
        raise ProtocolError(
            [
                ErrorItem(
                    fname,
                    _line_for(protocol._nodes, ("sweeps",)),
                    "sweeps",
                    f"the plan takes {plan.total_s / 3600:.4g} h of rig time ({len(plan)} steps of settle "
                    f"+ measure): a protocol longer than {MAX_PLAN_S / 3600:g} h needs --allow-long "
                    f"(rig check --allow-long, rig run --allow-long)",
                )
            ]
        )
    return plan
