"""Offline model evaluation of recorded sessions: the one place where many model runs are made.

Reports (`rig report`), their ablations and parameter fits (`rig fit`) all turn a session's steps
into model jobs and evaluate them here, on local worker processes by default or on a Dask cluster
(`--scheduler ADDRESS`, dask.distributed) with identical results: a job is a pure function of its
inputs (parameters, operating point, ablations, tolerance), so where it runs cannot change it.

    with Executor(scheduler=None, workers=2) as ex:
        points = session_points(rig.session.open("sessions/x.h5"))
        params = session_params(session)
        rows = ex.map(run_job, [job_for(p, params) for p in points], desc="model")
"""

from __future__ import annotations

from drivers.channels import MODEL_SIGNAL

import math
import os
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, Callable, Iterable, Protocol, Sequence, TypeVar

from model import Conditions, Model, ParameterError, Params
from model.params import ParameterSet

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client
    from distributed import Future as DaskFuture

    from rig.session import StepInfo

T = TypeVar("T")
R = TypeVar("R")

ABLATIONS = ("eddy", "inertance", "bulk", "prestress")  # Figs 8-9, as in `rig model --ablate`


class Progress(Protocol):
    """A progress bar (tqdm's): one tick per result."""

    def update(self, n: int = 1) -> object: ...


class OfflineError(RuntimeError):
    """An offline evaluation cannot be made (bad session, unreachable scheduler); the message says
    what and where."""


# -- jobs -------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Job:
    """One model operating point: everything the result depends on, nothing else."""

    params: Params
    conditions: Conditions
    ablate: tuple[str, ...] = ()
    rtol: float = 1e-3
    settle_s: float | None = None  # None: Model.default_timing
    window_s: float | None = None


def run_job(job: Job) -> dict[str, Any]:
    """Evaluate one job (in a worker): the operating point's summary, `OperatingPoint.as_dict()`."""
    op = Model(job.params, ablate=job.ablate, rtol=job.rtol).operating_point(
        job.conditions, job.settle_s, job.window_s
    )
    return op.as_dict()


# -- sessions -> jobs -------------------------------------------------------------------------------


@dataclass(frozen=True)
class StepPoint:
    """A recorded step: its setpoints as model conditions and what the summary says was measured."""

    index: int
    label: str
    status: str
    conditions: Conditions
    settle_s: float
    measure_s: float
    measured: dict[str, float] = field(default_factory=dict)  # the step's /summary row (numbers)
    #: whether settle_s counts from the start of the drive ramp (sessions recorded since the ramp
    #: became part of the settle: root attribute `settle_includes_ramp`); False: it followed it
    settle_includes_ramp: bool = True

    @property
    def lead_s(self) -> float:
        """Rig time from the start of the step's drive ramp to the start of its measurement."""
        settle = self.settle_s if math.isfinite(self.settle_s) else 0.0
        if self.settle_includes_ramp:
            return settle
        ramp = float(self.measured.get("ramp_s", 0.0))
        return settle + (ramp if math.isfinite(ramp) else 0.0)


class RecordedSession(Protocol):
    """What the offline tools read of a recorded session: a rig.session.Session, or the
    report's ReportSession around one (pandas and h5py are untyped: their objects stay Any)."""

    @property
    def path(self) -> Path: ...
    @property
    def summary(self) -> pd.DataFrame | None: ...  # indexed by step
    @property
    def steps(self) -> Sequence[StepInfo]: ...
    @property
    def file(self) -> Any: ...  # the open h5py.File (a catalog session's: its stand-in)
    @property
    def files(self) -> Mapping[str, str]: ...  # /meta's verbatim files by name


def session_points(session: RecordedSession, completed_only: bool = True) -> list[StepPoint]:
    """The steps of a session (rig.session.Session) that have a summary row, in step order."""
    summ = session.summary
    if summ is None or len(summ) == 0:
        return []
    infos = {s.index: s for s in session.steps}
    try:
        in_settle = bool(session.file.attrs.get("settle_includes_ramp", False))
    except Exception:  # noqa: BLE001 - not an h5py-backed session: the current timing
        in_settle = True
    out: list[StepPoint] = []
    for i, row in summ.sort_index().iterrows():  # the summary is indexed by step
        i = int(i)
        status = str(row.get("status", ""))
        if completed_only and status != "completed":
            continue
        try:
            cond = Conditions(
                frequency_hz=float(row["frequency_hz"]),
                vpp_v=float(row["vpp_v"]),
                bias_v=float(row["bias_v"]),
                accumulator_pa=float(row["accumulator_pa"]),
                load_kg=float(row["load_kg"]),
            )
        except (KeyError, ValueError) as e:
            raise OfflineError(
                f"{session.path}: step {i}: setpoints unusable as model conditions: {e}"
            ) from None
        measured = {
            k: float(v)
            for k, v in row.items()
            if isinstance(v, (int, float)) and not isinstance(v, bool)
        }
        info = infos.get(i)
        out.append(
            StepPoint(
                index=i,
                label=str(getattr(info, "label", "") or ""),
                status=status,
                conditions=cond,
                settle_s=float(row.get("settle_s", math.nan)),
                measure_s=float(row.get("measure_s", math.nan)),
                measured=measured,
                settle_includes_ramp=in_settle,
            )
        )
    return out


def session_params(
    session: RecordedSession, params_file: str | os.PathLike | None = None, sets: Sequence[str] = ()
) -> Params:
    """The model parameters a session ran with (stored verbatim in it), then `params_file`, then
    NAME=VALUE overrides."""
    ps = ParameterSet()
    text = session.files.get("parameters.yaml")
    try:
        if text:
            ps.override_text(text, f"{session.path}:/meta/parameters.yaml")
        if params_file:
            ps.override_file(Path(params_file))
        if sets:
            ps.override_strings(tuple(sets))
    except ParameterError as e:
        raise OfflineError(str(e)) from None
    return ps.params()


def job_for(
    point: StepPoint, params: Params, ablate: Iterable[str] = (), rtol: float = 1e-3
) -> Job:
    """The model job for a recorded step (steady operating point, default settle and window)."""
    return Job(params=params, conditions=point.conditions, ablate=tuple(ablate), rtol=rtol)


# -- where jobs run ---------------------------------------------------------------------------------


class Executor:
    """Runs `fn` over items, results in input order: in this process (workers=1), on local worker
    processes (default: all cores) or on a Dask cluster (`scheduler` = its address, e.g.
    tcp://10.0.0.5:8786; the workers need meha-rig installed)."""

    def __init__(
        self, scheduler: str | None = None, workers: int | None = None, progress: bool | None = None
    ) -> None:
        self.scheduler = scheduler
        self.workers = int(workers) if workers else (os.cpu_count() or 1)
        self.progress = progress  # None: tqdm decides (off when stderr is not a tty)
        self._pool: ProcessPoolExecutor | None = None
        self._client: Client | None = None
        if scheduler:
            try:
                from distributed import Client
            except ImportError:
                raise OfflineError(
                    "--scheduler needs dask.distributed: pip install 'dask[distributed]'"
                ) from None
            try:
                self._client = Client(scheduler, timeout="10s", set_as_default=False)
            except (OSError, TimeoutError) as e:
                raise OfflineError(f"cannot reach the Dask scheduler at {scheduler}: {e}") from None
        elif self.workers > 1:
            self._pool = ProcessPoolExecutor(max_workers=self.workers)

    def describe(self) -> str:
        if self._client is not None:
            n = len(self._client.scheduler_info().get("workers", {}))
            return f"dask scheduler {self.scheduler} ({n} workers)"
        return "this process" if self._pool is None else f"{self.workers} local processes"

    def map(self, fn: Callable[[T], R], items: Sequence[T], desc: str | None = None) -> list[R]:
        return self.start_map(fn, items, desc)()

    def start_map(
        self, fn: Callable[[T], R], items: Sequence[T], desc: str | None = None
    ) -> Callable[[], list[R]]:
        """`map` started now on the workers or the cluster: a function that waits for the
        results (in input order) and gives them; the caller works meanwhile. In this process
        (workers=1) the items run when the function is called."""
        items = list(items)
        if not items:
            return lambda: []
        if self._client is not None:
            futures = self._client.map(fn, items, pure=False)
            return lambda: self._wait(lambda bar: self._gather(futures, bar), len(items), desc)
        if self._pool is None:
            return lambda: self._wait(lambda bar: _each(fn, items, bar), len(items), desc)
        pending = [self._pool.submit(fn, it) for it in items]
        return lambda: self._wait(lambda bar: _each(Future.result, pending, bar), len(items), desc)

    def _gather(self, futures: list[DaskFuture], bar: Progress) -> list[Any]:
        from distributed import as_completed

        assert self._client is not None
        for _ in as_completed(futures, loop=self._client.loop):
            bar.update(1)
        return self._client.gather(futures)

    def _wait(self, run: Callable[[Progress], list[R]], n: int, desc: str | None) -> list[R]:
        from tqdm import tqdm

        bar = tqdm(
            total=n,
            unit="run",
            desc=desc,
            file=sys.stderr,
            disable=(not self.progress) if self.progress is not None else None,
            leave=False,
        )
        try:
            return run(bar)
        finally:
            bar.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
        if self._client is not None:
            self._client.close()
            self._client = None

    def __enter__(self) -> "Executor":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _each(fn: Callable[[T], R], items: Sequence[T], bar: Progress) -> list[R]:
    """fn over items in order, one tick of the progress bar each."""
    out = []
    for it in items:
        out.append(fn(it))
        bar.update(1)
    return out


# -- waveform jobs (rig report: sessions recorded without the live twin) ----------------------------

#: measured channel -> model signal, as the live twin compares them (the one table: drivers/channels.py)
WAVE_SIGNALS = MODEL_SIGNAL


@dataclass(frozen=True)
class WaveJob:
    """A model time series for a recorded step: from the bias equilibrium at `t0_s` (rig clock) to
    `t1_s` under a constant sine drive U = bias + Vpp/2 sin(2 pi f t + phase_rad), sampled at
    `rate_hz`. `phase_rad` aligns the model's drive with the rig's generator (0: not aligned)."""

    params: Params
    conditions: Conditions
    t0_s: float
    t1_s: float
    phase_rad: float = 0.0
    rate_hz: float = 10_000.0
    ablate: tuple[str, ...] = ()
    rtol: float = 1e-3


def run_waveform(job: WaveJob) -> dict[str, Any]:
    """Evaluate a WaveJob (in a worker): {"t_s": grid, "signals": {channel: values (SI)}} with the
    measured channels' names (WAVE_SIGNALS)."""
    import numpy as np
    from model import SineDrive

    c = job.conditions
    m = Model(job.params, ablate=job.ablate, rtol=job.rtol)
    n = max(2, int(round((job.t1_s - job.t0_s) * job.rate_hz)) + 1)
    grid = np.linspace(job.t0_s, job.t1_s, n)
    drive = SineDrive(c.frequency_hz, c.vpp_v, c.bias_v, job.phase_rad)
    s = m.start(c, drive, t0=job.t0_s)
    _, r = m.advance(s, job.t1_s, t_out=grid)
    return {"t_s": grid, "signals": {ch: np.asarray(r[sig]) for ch, sig in WAVE_SIGNALS.items()}}


def run_task(task: Job | WaveJob) -> dict[str, Any]:
    """One entry point for mixed batches (an operating point or a waveform), so a report's model
    runs of every kind go through a single `Executor.map`."""
    if isinstance(task, WaveJob):
        return run_waveform(task)
    return run_job(task)
