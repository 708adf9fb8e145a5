"""`rig trend SESSIONS... --params NAME[,NAME]`: the actuator's health across sessions
(rig/offline/trend.py; docs/trend.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

import click

from rig.cli.catalog import catalog_query_options
from rig.cli.errors import RigUsageError
from rig.cli.offline_opts import executor_options, fit_options, open_executor

if TYPE_CHECKING:
    from rig.offline.trend import TrendResult


def _baseline(text: str | None) -> tuple[int | None, Path | None]:
    if text is None:
        return None, None
    if text.strip().isdigit():
        return int(text), None
    p = Path(text)
    if not p.is_file():
        raise RigUsageError(
            f"--baseline {text!r}: neither a number of sessions (2 or more) nor "
            f"a trend JSON file that exists"
        )
    return None, p


def _write(out: Path, res: TrendResult) -> Path:
    """The trend's HTML page, JSON and CSV beside each other at `out`."""
    from rig.offline import trend_output as TO
    from rig.session.outfiles import replace_file  # never written through a planted symlink

    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        replace_file(out, TO.to_html(res))
        replace_file(out.with_suffix(".json"), json.dumps(TO.to_json(res), indent=1))
        replace_file(out.with_suffix(".csv"), TO.to_csv(res))
    except OSError as e:
        raise RigUsageError(f"{out}: cannot write ({e.strerror})") from None
    return out


@click.command()
@click.argument(
    "sessions",
    nargs=-1,
    required=False,
    metavar="SESSION.h5 [MORE.h5 ...]",
    type=click.Path(dir_okay=False),
)
@click.option(
    "--params",
    "names",
    required=True,
    metavar="NAME[,NAME]",
    help="The model parameters fitted on every session (names as in "
    "model/parameters.yaml, e.g. k_R,dV_air).",
)
@click.option(
    "--baseline",
    "baseline",
    metavar="N|FILE",
    default=None,
    help="The first N sessions in time (default: half of them, 2 to 5), or the JSON "
    "of an earlier rig trend.",
)
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False),
    default="trend.html",
    show_default=True,
    help="The HTML page; trend.json and trend.csv go beside it.",
)
@click.option(
    "--candidates",
    default=",".join(["V_g0", "dV_air", "k_R", "K", "sig0"]),
    show_default=True,
    metavar="NAME[,NAME...]",
    help="The parts the attribution considers (model parameters).",
)
@catalog_query_options()
@executor_options
@fit_options("each session's fit")
def trend(sessions, names, baseline, out, candidates, scheduler, workers, rtol, max_evals):
    """Fit the same parameters on every session and flag where the actuator drifts.

    Each session is fitted on its own (rig fit's least squares on the steps' flows, standard
    errors from the Jacobian). The baseline band is the baseline sessions' mean +- 3 sigma; a
    session whose parameter leaves it by 3 sigma or more (its own standard error included) is
    flagged, and its measured signature (flow, per-channel means and peaks per step, against the
    baseline sessions) is compared with each candidate part's model sensitivity to name the most
    likely changed part, with the evidence. Writes an HTML page, a JSON and a CSV table.

    Example: rig trend sessions/*_smoke.h5 --params k_R --baseline 5; or the sessions a
    catalog query finds (docs/catalog.md): rig trend --catalog URL --where "rig == 'b2'" ...
    """
    from rig.offline.fit_data import FitError
    from rig.offline.fit import FitOptions
    from rig.offline.executor import OfflineError
    from rig.offline import trend as T
    from rig.session import SessionFileError

    nb, bfile = _baseline(baseline)
    opts = T.TrendOptions(
        names=tuple(n.strip() for n in names.split(",") if n.strip()),
        baseline_n=nb,
        baseline_file=bfile,
        candidates=tuple(c.strip() for c in candidates.split(",") if c.strip()),
        fit=FitOptions(rtol=rtol, max_evaluations=max_evals),
    )
    try:
        records = T.read_records(sessions)  # a damaged file is one line before the model compiles
        with open_executor(scheduler, workers) as ex:
            res = T.run_trend(sessions, opts, ex, lambda s: click.echo(s, err=True), records)
    except (T.TrendError, FitError, OfflineError, SessionFileError) as e:
        raise RigUsageError(str(e)) from None
    out = _write(Path(out), res)
    for n in opts.names:
        b = res.baseline.params[n]
        click.echo(
            f"{n}: baseline {b.mean:.6g} {b.unit}, sigma {b.sigma:.3g} ({res.baseline.source})"
        )
    for k, f in enumerate(res.fits):
        pts = [p for p in res.points if p.session == k]
        a = next((a for a in res.attributions if a.session == k), None)
        txt = "  ".join(f"{p.name} {p.value:.6g} +- {p.std_error:.2g} (z {p.z:+.1f})" for p in pts)
        flag = "  FLAGGED" if any(p.flagged for p in pts) else ""
        why = f" -> most likely {a.best.part} ({a.best.name})" if a and a.best else ""
        click.echo(f"{Path(f.record.path).name}  {txt}{flag}{why}")
    for a in res.attributions:
        click.echo(f"evidence for {Path(res.fits[a.session].record.path).name}:")
        for line in a.evidence:
            click.echo(f"  {line}")
    click.echo(f"written: {out}, {out.with_suffix('.json')}, {out.with_suffix('.csv')}")
