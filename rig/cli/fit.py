"""`rig fit`: identify model parameters from recorded sessions (least squares on the steps' flows).

The fit itself is `rig.offline.fit` (pure); this module parses options, prints and writes the file.
"""

from __future__ import annotations

import math
import shlex
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import click

from rig.cli.catalog import QUERY_META, catalog_query_options
from rig.cli.errors import RigUsageError
from rig.cli.offline_opts import executor_options, fit_options, open_executor

if TYPE_CHECKING:
    from rig.offline.fit_data import FitData
    from rig.offline.fit import FitOptions, FitResult


def _names(text: str) -> list[str]:
    return [n.strip() for n in text.split(",") if n.strip()]


def _unit(u: str) -> str:
    return "" if u == "1" else f" {u}"


def _echo_err(s: str) -> None:
    click.echo(s, err=True)


def format_residuals(result) -> list[str]:
    """The table of flows per step before and after, and the RMS (L/min)."""
    multi = len(result.sessions) > 1
    lines = [
        f"{'session ' if multi else ''}{'step':>4} {'f Hz':>6} {'Vpp':>5} {'acc MPa':>7} "
        f"{'load kg':>7} {'measured':>9} {'before':>9} {'after':>9} {'err before':>10} "
        f"{'err after':>10}   (flows in L/min)"
    ]
    for s in result.steps:
        c = s.conditions
        lines.append(
            f"{f'{s.session:>7} ' if multi else ''}{s.index:>4} {c.frequency_hz:>6g} "
            f"{c.vpp_v:>5g} {c.accumulator_pa / 1e6:>7g} {c.load_kg:>7g} "
            f"{s.measured_lpm:>9.4f} {s.before_lpm:>9.4f} {s.after_lpm:>9.4f} "
            f"{s.before_lpm - s.measured_lpm:>+10.4f} {s.after_lpm - s.measured_lpm:>+10.4f}"
        )
    lines.append(
        f"RMS flow residual: {result.rms_before_lpm:.4f} L/min before, "
        f"{result.rms_after_lpm:.4f} L/min after"
    )
    return lines


def format_parameters(result) -> list[str]:
    lines = [
        f"{'parameter':<10} {'start':>12} {'fitted':>12} {'std error':>10} {'change':>8}  unit"
    ]
    for p in result.parameters:
        se = f"{p.std_error:>10.3g}" if math.isfinite(p.std_error) else f"{'n/a':>10}"
        at_bound = "  (at its bound)" if p.fitted <= p.lo or p.fitted >= p.hi else ""
        lines.append(
            f"{p.name:<10} {p.start:>12.6g} {p.fitted:>12.6g} {se} "
            f"{p.change_pct:>+7.2f}%  {p.unit}{at_bound}"
        )
    if len(result.parameters) > 1:
        names = [p.name for p in result.parameters]
        lines.append(
            "correlation: "
            + "; ".join(
                f"{names[i]}~{names[j]} {result.correlation[i][j]:+.3f}"
                for i in range(len(names))
                for j in range(i + 1, len(names))
            )
        )
    if result.dof <= 0:
        lines.append(
            f"no standard errors: {result.n_residuals} residuals for "
            f"{len(result.parameters)} parameters (n - p = 0)"
        )
    return lines


@click.command()
@click.argument(
    "sessions",
    nargs=-1,
    required=False,
    metavar="SESSION.h5 [MORE.h5 ...]",
    type=click.Path(dir_okay=False, path_type=Path),
)
@click.option(
    "--params",
    "names",
    required=True,
    metavar="NAME[,NAME...]",
    help="The model parameters to identify (names as in model/parameters.yaml, e.g. "
    "fn_amp,lam_s); the others keep the sessions' values.",
)
@click.option(
    "--out",
    "out_file",
    type=click.Path(dir_okay=False, path_type=Path),
    default=Path("fitted.yaml"),
    show_default=True,
    help="The fitted parameter file (nominal layout; use it with --params elsewhere).",
)
@click.option(
    "--waveforms",
    is_flag=True,
    help="Fit the measured pressure waveforms too (phase-aligned; see docs/offline.md).",
)
@click.option(
    "--waveform-channels",
    "wave_channels",
    default="p_h",
    show_default=True,
    metavar="CH[,CH...]",
    help="With --waveforms: which pressures (p_h, p_ch, p_l); one time shift per step "
    "for all of them.",
)
@catalog_query_options(as_type=Path)
@executor_options
@fit_options("the fit (each runs every step once; Jacobians apart)")
def fit(sessions, names, out_file, waveforms, wave_channels, scheduler, workers, rtol, max_evals):
    """Identify model parameters from recorded sessions.

    Least squares (scipy) of the model's flow against each completed step's measured flow
    (`flow_lpm` in the session summary), optionally with the pressure waveforms, in scaled variables
    and within each parameter's range from the parameter file. The Jacobian is by finite
    differences, all its model runs in parallel (local processes or --scheduler). Standard errors:
    cov = s^2 (J^T J)^-1 at the solution, s^2 = SSR/(n - p).

    Writes the fitted parameter file (every parameter in the nominal layout; the fitted ones with
    `std_error`; the sessions' paths and SHA-256 under a top-level `fit` key) and prints the flows
    per step before and after.

    Example: rig fit sessions/x.h5 --params fn_amp,lam_s --out fitted.yaml; from a catalog:
    rig fit --catalog URL --where "rig == 'bench-2'" --params k_R
    """
    from rig.offline.fit import WAVEFORM_CHOICES, FitOptions, check_names
    from rig.offline.fit_data import FitError, load_sessions
    from rig.offline.fit_yaml import fitted_yaml
    from rig.session import SessionFileError

    channels = _waveform_channels(wave_channels, WAVEFORM_CHOICES)
    try:
        chosen = check_names(_names(names))
        data = load_sessions(sessions, waveforms=waveforms, channels=channels)
    except (FitError, SessionFileError) as e:  # a damaged session: one line, exit 2
        raise RigUsageError(str(e)) from None
    opts = FitOptions(
        rtol=rtol, waveforms=waveforms, waveform_channels=channels, max_evaluations=max_evals
    )
    result = _run_fit(data, chosen, opts, scheduler, workers)
    for line in format_residuals(result) + [""] + format_parameters(result):
        click.echo(line)
    _warn_correlated(result)
    if not result.success:
        click.echo(f"warning: the fit stopped before converging ({result.message})", err=True)
    query = click.get_current_context().meta.get(QUERY_META)
    cmd = _fit_command(sessions, chosen, channels if waveforms else None, rtol, max_evals, query)
    _write_fitted(out_file, fitted_yaml(result, data.param_text, command=cmd))
    click.echo(
        f"{result.model_evaluations} model runs ({result.residual_evaluations} residual "
        f"evaluations, {result.jacobian_evaluations} Jacobians); fitted parameters "
        f"written to {out_file}",
        err=True,
    )


def _run_fit(
    data: FitData,
    chosen: Sequence[str],
    opts: FitOptions,
    scheduler: str | None,
    workers: int | None,
) -> FitResult:
    """The fit of `chosen` to `data`, its model runs on local workers or a Dask cluster (said on
    stderr, with its progress); a usage error if it cannot be done."""
    from rig.offline.executor import OfflineError
    from rig.offline.fit_data import FitError
    from rig.offline.fit import fit as run_fit

    try:
        with open_executor(scheduler, workers) as ex:
            _echo_err(
                f"fitting {', '.join(chosen)} to {len(data.steps)} steps of "
                f"{len(data.sessions)} session(s) on {ex.describe()}"
            )
            return run_fit(data, chosen, ex, opts, progress=_echo_err)
    except (FitError, OfflineError) as e:
        raise RigUsageError(str(e)) from None


def _waveform_channels(wave_channels: str, allowed: tuple[str, ...]) -> tuple[str, ...]:
    """The --waveform-channels list, deduplicated in order; a usage error for an unknown name."""
    channels = tuple(dict.fromkeys(c.strip() for c in wave_channels.split(",") if c.strip()))
    bad = [c for c in channels if c not in allowed]
    if bad or not channels:
        raise RigUsageError(
            f"--waveform-channels: {', '.join(bad) or 'none given'}: "
            f"allowed are {', '.join(allowed)}"
        )
    return channels


def _warn_correlated(result: FitResult) -> None:
    """A warning on stderr for each pair of fitted parameters correlated beyond 0.99."""
    names = [p.name for p in result.parameters]
    for i in range(len(names)):
        for j in range(i + 1, len(names)):
            if abs(result.correlation[i][j]) > 0.99:
                click.echo(
                    f"warning: {names[i]} and {names[j]} are correlated "
                    f"{result.correlation[i][j]:+.3f}: these steps hardly separate them "
                    f"(their standard errors are large for that reason)",
                    err=True,
                )


def _fit_command(
    sessions: Sequence[Path],
    chosen: Sequence[str],
    channels: tuple[str, ...] | None,
    rtol: float,
    max_evals: int,
    query: tuple[str, str | None] | None = None,
) -> str:
    """The command line recorded in the fitted file (channels: None without --waveforms;
    query: the --catalog URL and --where EXPR the sessions came from)."""
    return " ".join(
        [
            "rig fit",
            *(
                ["--catalog", shlex.quote(query[0])]
                + (["--where", shlex.quote(query[1])] if query[1] else [])
                if query
                else [shlex.quote(str(s)) for s in sessions]
            ),
            "--params",
            ",".join(chosen),
            *(
                ["--waveforms", "--waveform-channels", ",".join(channels)]
                if channels is not None
                else []
            ),
            "--rtol",
            f"{rtol:g}",
            "--max-evals",
            str(max_evals),
        ]
    )


def _write_fitted(out_file: Path, text: str) -> None:
    """Write the fitted parameter file (never through a symlink); a usage error if it cannot."""
    try:
        out_file.parent.mkdir(parents=True, exist_ok=True)
        from rig.session.outfiles import replace_file

        replace_file(out_file, text)  # never written through a symlink
    except OSError as e:
        raise RigUsageError(f"{out_file}: cannot write ({e.strerror})") from None
