"""`rig check PROTOCOL` and `rig protocols` (click commands; the `rig` group registers them).

Bad input prints the ProtocolError (file:line: field: message) on stderr and exits with code 2,
never a traceback.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

from rig.cli.calibration import allow_expired_option, refuse_expired

if TYPE_CHECKING:
    from rig.protocol import load as P


def _dur(s: float) -> str:
    s = float(s)
    if s < 60:
        return f"{s:.1f} s"
    m, sec = divmod(s, 60)
    if m < 60:
        return f"{int(m)} min {sec:04.1f} s"
    h, m = divmod(m, 60)
    return f"{int(h)} h {int(m):02d} min"


def _fail(err: "P.ProtocolError") -> None:
    click.echo(f"error: protocol rejected\n{err}", err=True)
    raise SystemExit(2)


def _fail_rig(err: Exception) -> None:
    click.echo(f"error: rig file rejected\n{err}", err=True)
    raise SystemExit(2)


_COLS = [
    ("step", "", 4),
    ("frequency", "Hz", 9),
    ("Vpp", "V", 5),
    ("bias", "V", 5),
    ("accumulator", "MPa", 11),
    ("load", "kg", 5),
    ("ramp", "s", 5),
    ("settle", "s", 6),
    ("measure", "s", 7),
]


def format_steps(plan: "P.Plan", travel: tuple = ()) -> str:
    """The steps, one a line; `travel` (rig.protocol.stroke.StepTravel each): a stroke column."""
    cols = _COLS + ([("stroke", "m", 6)] if travel else [])
    head1 = "  ".join(f"{n:>{w}}" for n, _u, w in cols) + "  operator prompts"
    head2 = "  ".join(f"{('[' + u + ']') if u else '':>{w}}" for _n, u, w in cols)
    lines = [head1, head2]
    for s in plan.steps:
        sp = s.setpoints
        vals = [
            str(s.index),
            f"{sp.frequency_hz:g}",
            f"{sp.vpp_v:g}",
            f"{sp.bias_v:g}",
            f"{sp.accumulator_mpa:g}",
            f"{sp.load_kg:g}",
            f"{s.ramp_s:g}",
            f"{s.settle_s:g}",
            f"{s.measure_s:g}",
        ] + ([f"{travel[s.index].need_m:.3f}"] if travel else [])
        row = "  ".join(f"{v:>{w}}" for v, (_n, _u, w) in zip(vals, cols))
        if s.prompts:
            row += "  " + "; ".join(p.text for p in s.prompts)
        lines.append(row)
    return "\n".join(lines)


def settle_bounds(plan: "P.Plan") -> list[str]:
    """`settle: auto`'s bounds, one line per distinct (tolerance, min, max) with its steps."""
    groups: dict[tuple[float, float, float], list[int]] = {}
    for st in plan.steps:
        a = st.settle_auto
        if a is not None:
            groups.setdefault((a.tolerance_pct, a.min_s, a.max_s), []).append(st.index)
    lines = []
    for (tol, lo, hi), idx in groups.items():
        lines.append(
            f"settle: auto on {len(idx)} step(s) ({idx[0]}..{idx[-1]}): until the flow drifts "
            f"< {tol:g} % cycle to cycle, between settle_min_s {lo:.4g} s and settle_max_s "
            f"{hi:.4g} s (the duration counts settle_max_s)"
        )
    return lines


def suspenders(checked: "P.RigPlan") -> list[str]:
    """What suspends the run (the protocol's `suspend:` block, or the operator's pause only)."""
    from rig.run.suspend import suspenders_of

    if checked.plan.protocol.defaults.suspend is None:
        return [
            "suspend: the operator's pause only (key p, rig pause; the drive held output off; "
            "defaults.suspend adds conditions)"
        ]
    from rig.run.suspenders import describe

    return describe(suspenders_of(checked.plan), checked.limits.sensor_timeout_s)


@click.command("check")
@click.argument("protocol_file", metavar="PROTOCOL.yaml")
@click.option(
    "--rig",
    "rig_file",
    metavar="FILE",
    default=None,
    help="Rig file whose limits apply, as for `rig run` (default: the protocol's "
    "`rig`, else the built-in simulated rig).",
)
@click.option("--allow-long", is_flag=True, help="Accept a protocol of more than 24 h of rig time.")
@click.option("--quiet", "-q", is_flag=True, help="Print only the summary, not every step.")
@allow_expired_option
def check(
    protocol_file: str,
    rig_file: str | None,
    allow_long: bool,
    quiet: bool,
    allow_expired_calibration: bool = False,
) -> None:
    """Validate a protocol against its own limits and the rig's, exactly as `rig run` does, and
    print its expanded steps, the limits in force and the estimated duration. Exits 2 if the
    protocol (or the rig file) is rejected."""
    from drivers.bench.rigfile import RigFileError
    from rig.cli.model_compile import compile_if_needed
    from rig.protocol import load as P

    try:  # (the model compiled, announced, only once the rest has passed: the stroke check runs it)
        checked = P.load_on_rig(
            protocol_file, rig_file, allow_long=allow_long, before_model=compile_if_needed
        )
    except P.ProtocolError as e:
        _fail(e)
        return
    except RigFileError as e:
        _fail_rig(e)
        return
    refuse_expired(checked.config, allow_expired_calibration)  # exit 2 naming each channel
    plan = checked.plan
    pr = plan.protocol
    click.echo(f"protocol  {pr.name}  ({plan.source})")
    click.echo(f"          {pr.description}")
    if pr.operator:
        click.echo(f"operator  {pr.operator}")
    click.echo(f"rig       {checked.config.name}  ({checked.rig_path})")
    if not quiet:
        click.echo("")
        click.echo(format_steps(plan, checked.travel))
    click.echo("")
    click.echo("limits in force (the stricter of protocol and rig):")
    for line in checked.limits.describe():
        click.echo(line)
    click.echo("")
    click.echo(f"{len(plan)} steps, {plan.prompt_count} operator prompts")
    from rig.protocol.stroke import describe_travel

    for line in describe_travel(checked.config, checked.travel):
        click.echo(line)
    for line in settle_bounds(plan):
        click.echo(line)
    for line in suspenders(checked):
        click.echo(line)
    click.echo(
        f"estimated duration {_dur(plan.total_s)} (settle {_dur(plan.settle_s)}, of which "
        f"drive ramps {_dur(plan.ramp_s)}; measure {_dur(plan.measure_s)}; waiting for the "
        f"operator not counted)"
    )
    click.echo("OK")


@click.command("protocols")
def protocols() -> None:
    """List the protocols shipped with meha-rig."""
    from rig.protocol import load as P

    files = P.shipped()
    if not files:
        click.echo("no shipped protocols found", err=True)
        raise SystemExit(1)
    rows = []
    for f in files:
        try:
            plan = P.load(f, allow_long=True)  # a listing: long ones are shown
            rows.append((f.name, str(len(plan)), _dur(plan.total_s), plan.protocol.description))
        except P.ProtocolError as e:
            rows.append((f.name, "-", "-", f"INVALID: {e.errors[0]}"))
    w = max(len(r[0]) for r in rows)
    click.echo(f"{'file':<{w}}  {'steps':>5}  {'duration':>12}  description")
    for name, n, d, desc in rows:
        click.echo(f"{name:<{w}}  {n:>5}  {d:>12}  {desc}")
    click.echo(
        f"\n({P.shipped_dir()}; run one by name from any directory, e.g. `rig check {rows[0][0]}`)"
    )
