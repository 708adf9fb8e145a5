"""`rig report SESSION.h5 [MORE.h5 ...]`: the offline validation report (rig/offline/report.py)."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import click

from rig.cli.catalog import catalog_query_options
from rig.cli.errors import RigUsageError
from rig.cli.offline_opts import executor_options, open_executor

if TYPE_CHECKING:
    from rig.offline.report_build import Plan


def _parse_steps(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        steps = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise RigUsageError(
            f"--steps {text!r}: expected step indices separated by commas, e.g. 0,5,9"
        ) from None
    if not steps or any(i < 0 for i in steps):
        raise RigUsageError(f"--steps {text!r}: expected step indices >= 0, e.g. 0,5,9")
    return steps


@click.command()
@click.argument(
    "sessions",
    nargs=-1,
    required=False,
    metavar="SESSION.h5 [MORE.h5 ...]",
    type=click.Path(dir_okay=True),
)
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False),
    default="report.html",
    show_default=True,
    help="The HTML report; the JSON summary goes beside it (report.json).",
)
@click.option(
    "--steps",
    "steps",
    metavar="I,J,...",
    default=None,
    help="Steps whose waveforms are overlaid (default: the first, the middle and the "
    "last completed step of each session).",
)
@click.option(
    "--params",
    "params_file",
    type=click.Path(dir_okay=False),
    default=None,
    help="A parameter file (nominal layout, e.g. from rig fit): its model is shown "
    "beside the session's own (nominal) model.",
)
@catalog_query_options()
@executor_options
@click.option(
    "--no-ablations",
    "no_ablations",
    is_flag=True,
    help="Skip the ablation runs (no eddy current, no inertance, constant bulk "
    "modulus, constant pre-stress; Figs 8-9).",
)
@click.option(
    "--no-cache",
    "no_cache",
    is_flag=True,
    help="Run every operating point afresh, neither reading nor writing the model-run cache "
    "($RIG_MODEL_CACHE, default ~/.cache/meha-rig/model-runs; docs/report.md).",
)
def report(sessions, out, steps, params_file, scheduler, workers, no_ablations, no_cache):
    """Write a self-contained HTML validation report of recorded sessions and a JSON summary.

    For each session: provenance (protocol, rig and parameter file hashes, versions, status and,
    if it did not complete, where and why), flow against the swept setpoint measured and
    modelled (Figs 3-7), the flow error (Fig 9), the ablations (Figs 8-9), residual statistics
    per channel (bias, RMSE, NRMSE, R²) per step and overall, and waveform overlays. Several
    sessions are compared on the same axes. Every model run goes through rig.offline.executor (local
    processes, or Dask with --scheduler). Progress goes to stderr.

    Example: rig report sessions/*_sweep_200Hz.h5 --out report.html; or the sessions a
    catalog query finds (docs/catalog.md): rig report --catalog URL --where "rig == 'b2'"
    """
    from rig.offline import report as R
    from rig.session import SessionFileError

    step_sel = _parse_steps(steps)
    opts = R.Options(steps=step_sel, params_file=params_file, ablations=not no_ablations)
    opened = []
    t_start = time.monotonic()
    try:
        try:
            for p in sessions:
                opened.append(R.open_session(p))
            plan = R.plan_tasks(opened, opts)
        except (R.ReportError, SessionFileError) as e:
            raise RigUsageError(str(e)) from None
        with _start_models(plan, scheduler, workers, not no_cache) as runs:
            try:  # the measured side (and its waveform figures) while the model runs
                rep = R.build_report(opened, plan, runs.results, opts)
            except SessionFileError as e:  # damaged after all (check() read it whole)
                raise RigUsageError(str(e)) from None
        model_s = runs.wall_s
        rep.executor, rep.model_runs, rep.model_wall_s = runs.where, len(plan.tasks), model_s
        rep.model_runs_cached = runs.cached
        html_path, json_path = R.write_report(rep, out)
    finally:
        for s in opened:
            s.close()
    click.echo(
        f"rig report: model {model_s:.1f} s, total {time.monotonic() - t_start:.1f} s", err=True
    )
    click.echo(f"report  {html_path}")
    click.echo(f"summary {json_path}")


@dataclass
class ModelRuns:
    """A report's model runs under way (`_start_models`): `results()` waits for them."""

    where: str
    wait: Callable[[], list[dict[str, Any]]]
    t0: float
    cached: int = 0
    wall_s: float = 0.0  # from their start to when the report had them all (0: all cached)
    ran: bool = True  # False: every run from the cache

    def results(self) -> list[dict[str, Any]]:
        from rig.offline.executor import OfflineError

        try:
            got = self.wait()
        except OfflineError as e:
            raise RigUsageError(str(e)) from None
        if self.ran:
            self.wall_s = time.monotonic() - self.t0
        return got


@contextmanager
def _start_models(
    plan: Plan, scheduler: str | None, workers: int | None, use_cache: bool = True
) -> Iterator[ModelRuns]:
    """The report's model runs (`plan.tasks`) started: from the model-run cache where there, the
    others on local workers or a Dask cluster (none started when every run is cached), said on
    stderr; the caller works while they run and takes them with `results()` inside the block
    (where they ran, their wall seconds and how many came from the cache then filled in); a
    usage error if they cannot run."""
    from rig.offline import executor as offline
    from rig.offline import report_cache as C

    n_op = sum(1 for k in plan.keys if k[2] != "wave")
    n_wave = len(plan.keys) - n_op
    what = f"{len(plan.tasks)} model runs ({n_op} operating points" + (
        f", {n_wave} waveforms" if n_wave else ""
    )
    cache = C.open_cache(use_cache)
    t0 = time.monotonic()
    found, todo = C.lookup(cache, plan.tasks)
    if not todo:
        click.echo(f"rig report: {what}) all from the model-run cache", err=True)
        done = [r for r in found if r is not None]
        yield ModelRuns("the model-run cache", lambda: done, t0, len(found), ran=False)
        return
    try:
        with open_executor(scheduler, workers) as ex:
            where = ex.describe()
            hits = len(plan.tasks) - len(todo)
            click.echo(
                f"rig report: {what}"
                + (f", {hits} from the model-run cache" if hits else "")
                + f") on {where}",
                err=True,
            )
            wait = ex.start_map(offline.run_task, [plan.tasks[i] for i in todo], desc="model")
            runs = ModelRuns(where, lambda: C.fill(cache, plan.tasks, found, todo, wait()), t0)
            runs.cached = hits
            yield runs
    except offline.OfflineError as e:
        raise RigUsageError(str(e)) from None


def _run_models(plan, scheduler: str | None, workers: int | None, use_cache: bool = True):
    """The report's model runs, waited for: (their results, where they ran, their wall seconds,
    how many came from the cache) (benchmarks/report.py times them apart)."""
    with _start_models(plan, scheduler, workers, use_cache) as runs:
        results = runs.results()
    return results, runs.where, runs.wall_s, runs.cached
