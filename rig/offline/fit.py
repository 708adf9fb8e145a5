"""Parameter identification: least squares of the model against recorded sessions (`rig fit`).

Pure: recorded steps in, a `FitResult` out; model evaluations go through `rig.offline.executor.Executor`
(this process, local worker processes or a Dask cluster: the same numbers, jobs are pure). The
sessions are read by `rig.offline.fit_data.load_sessions`, the fitted file written by
`rig.offline.fit_yaml.fitted_yaml`.

Method
------
- Residuals: for every completed step, model flow minus measured flow [L/min]; the model flow is
  `rig.offline.executor.run_job` at the step's setpoints (the report's operating point, default settle and
  window), the measured one the session summary's `flow_lpm`. Unweighted: every step counts alike.
- Optionally (`waveforms=True`) the measured p_h series (or those of `waveform_channels`: p_h,
  p_ch, p_l) of each step's measure window against the model's on the step's own timeline: the model runs from its bias equilibrium at the start of
  the step's drive ramp (where the rig recentres the piston, so the high-side volume grows with
  x_L as on the rig) to the end of the measure window, and is shifted in time by the delta within
  one drive period that matches the samples best (the rig's drive phase against its clock is not
  recorded). Each sample's residual is (model - measured) / (measured peak-to-peak) * |measured
  flow| / sqrt(samples): a step's waveform at 100 % error of its ripple throughout weighs as much
  as a 100 % error of its flow, so the residuals stay in L/min. A step that does not start from
  rest (on the simulated rig: after a load change, the piston keeps moving) has a transient the
  model's run has not; it adds scatter (a larger s, larger standard errors).
- Variables: z = value / starting value (or / the range width when the start is 0), bounded by the
  parameter file's `range`; `scipy.optimize.least_squares` (trust region reflective).
- Jacobian: forward differences in z with a relative step `fd_rel_step` (1e-2 by default, flipped
  inwards at a bound). All p x n_steps shifted operating points of one Jacobian go to the executor
  in ONE `map` call (the base point is already known from the residual evaluation at the same z:
  residuals are cached by z), so several workers are busy at once.
- Standard errors from the Jacobian at the solution: cov = s^2 (J^T J)^-1 with s^2 = SSR/(n - p)
  (n residuals, p parameters): the errors the scatter of the residuals about the fitted model
  implies, assuming independent residuals of equal variance and a model that is right apart from
  the fitted parameters. Model-rig differences that are not noise (a systematic mismatch) show as
  scatter and so enlarge s, but the standard error does not bound a bias they cause.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable, Sequence

import numpy as np

from model import Conditions, ModelError, Params
from model.params import ParameterSet

from rig.offline.executor import Executor, Job, run_job

if TYPE_CHECKING:
    from scipy.optimize import OptimizeResult
from rig.offline.fit_data import (
    MAX_WAVE_SAMPLES,
    WAVEFORM_CHANNELS,
    FitData,
    FitError,
    FitStep,
    MeasuredWave,
    SessionRef,
    load_sessions,
    sha256_file,
)

__all__ = [
    "WAVEFORM_CHANNELS",
    "WAVEFORM_CHOICES",
    "MAX_WAVE_SAMPLES",
    "PHASE_GRID",
    "FitError",
    "SessionRef",
    "MeasuredWave",
    "FitStep",
    "FitData",
    "sha256_file",
    "load_sessions",
    "FitJob",
    "waveform_residuals",
    "run_fit_job",
    "FitOptions",
    "FitParameter",
    "StepResidual",
    "FitResult",
    "check_names",
    "fit",
]

#: the channels --waveform-channels may name (pressures: the same name in the session and the model)
WAVEFORM_CHOICES: tuple[str, ...] = ("p_h", "p_ch", "p_l")
#: time shifts per drive period tried in the waveform alignment (refined by a parabola)
PHASE_GRID = 256


# -- model jobs (run in workers: importable, pure) --------------------------------------------------


@dataclass(frozen=True)
class FitJob:
    job: Job
    waves: tuple[MeasuredWave, ...] = ()


def waveform_residuals(job: Job, waves: Sequence[MeasuredWave]) -> list[np.ndarray]:
    """(model - measured) at each measured sample [the channel's units]. The model runs the
    step's timeline from its bias equilibrium at t = 0 (the start of the rig's drive ramp, where
    the piston is recentred: the high-side volume then grows with x_L as on the rig) and is shifted
    in time by the delta in [-T/2, T/2) (T: the drive period) that fits the samples best: the rig's
    drive phase against its clock is not recorded. One delta for all the step's channels (one
    drive, one clock), chosen on their summed squared residuals, each scaled by the channel's
    measured peak-to-peak: the phases of the channels against each other are fitted too."""
    from model import Model

    f = job.conditions.frequency_hz
    if f <= 0 or not waves:
        raise ModelError("a waveform needs a drive frequency > 0")
    T = 1.0 / f
    t_lo = max(0.0, min(float(w.t_s.min()) for w in waves) - T)
    t_hi = max(float(w.t_s.max()) for w in waves) + T
    dt = T / max(64, int(math.ceil(20_000 * T)))
    t = t_lo + np.arange(int(math.ceil((t_hi - t_lo) / dt)) + 1) * dt
    m = Model(job.params, ablate=job.ablate, rtol=job.rtol)
    s = m.start(job.conditions)
    if t_lo > 0:
        s, _ = m.advance(s, t_lo, t_out=np.array([t_lo]), signals=False)
    _, r = m.advance(s, float(t[-1]), t_out=t)
    shifts = (np.arange(PHASE_GRID) / PHASE_GRID - 0.5) * T
    ys = [r[w.channel] for w in waves]
    scales = [1.0 / max(w.ptp, 1e-30) ** 2 for w in waves]
    sse = np.array(
        [
            sum(
                sc * np.sum((np.interp(w.t_s + d, t, y) - w.value) ** 2)
                for w, y, sc in zip(waves, ys, scales)
            )
            for d in shifts
        ]
    )
    g = int(np.argmin(sse))
    a, b, c = sse[max(g - 1, 0)], sse[g], sse[min(g + 1, PHASE_GRID - 1)]
    den = a - 2 * b + c
    frac = float(np.clip(0.5 * (a - c) / den, -1, 1)) if den > 0 and 0 < g < PHASE_GRID - 1 else 0.0
    d = shifts[g] + frac * T / PHASE_GRID
    return [np.interp(w.t_s + d, t, y) - w.value for w, y in zip(waves, ys)]


def run_fit_job(fj: FitJob) -> dict[str, Any]:
    """One step's model evaluation for the fit: its flow (as `run_job`: the report's operating
    point) and, with waveforms, the waveform residuals. A failed integration gives NaN (the
    optimiser then shortens its step)."""
    try:
        out: dict[str, Any] = {"flow_lpm": float(run_job(fj.job)["flow_lpm"]), "error": ""}
        if fj.waves:
            out["waves"] = waveform_residuals(fj.job, fj.waves)
    except ModelError as e:
        out = {"flow_lpm": math.nan, "error": str(e)}
    return out


# -- the fit ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FitOptions:
    # rtol 1e-4: measured at 225 Hz, free load, the flow's scatter about a straight line over
    # +-0.1 % parameter changes is 4-7e-7 of the flow at rtol 1e-4 (8-11e-7 at 1e-3) for lam_s,
    # fn_amp, k_R, c_R, dV_air, and its level moves by ~1e-4 between the two tolerances. With a
    # forward step of 1e-2 that scatter is <= 1e-4 of the flow per unit z in the Jacobian, against
    # sensitivities d(ln q)/d(ln value) of 0.02 (c_R) to 1.2 (lam_s): the Jacobian is the
    # model's, not its integrator's noise; the step's truncation error (~h/2 of the curvature) is
    # around 1 % and affects only the convergence path and the standard errors, not the minimum.
    rtol: float = 1e-4
    fd_rel_step: float = 1e-2
    waveforms: bool = False
    waveform_channels: tuple[str, ...] = WAVEFORM_CHANNELS
    max_evaluations: int = 40  # residual vectors (least_squares' max_nfev), Jacobians apart
    xtol: float = 1e-5  # relative parameter change: far below any standard error
    ftol: float = 1e-8


@dataclass(frozen=True)
class FitParameter:
    name: str
    unit: str  # the parameter file's unit (values below are in it)
    start: float
    fitted: float
    std_error: float
    lo: float
    hi: float

    @property
    def change_pct(self) -> float:
        return 100.0 * (self.fitted - self.start) / self.start if self.start else math.nan


@dataclass(frozen=True)
class StepResidual:
    session: int
    index: int
    conditions: Conditions
    measured_lpm: float
    before_lpm: float
    after_lpm: float


@dataclass(frozen=True)
class FitResult:
    parameters: tuple[FitParameter, ...]
    correlation: tuple[tuple[float, ...], ...]
    steps: tuple[StepResidual, ...]
    sessions: tuple[SessionRef, ...]
    params: Params  # the fitted set (SI)
    start_params: Params
    rms_before_lpm: float  # RMS of the flow residuals
    rms_after_lpm: float
    cost_before: float  # 0.5 * sum of squared residuals (flow and waveform), (L/min)^2
    cost_after: float
    n_residuals: int
    dof: int
    s2: float  # SSR/(n - p), (L/min)^2
    residual_evaluations: int
    jacobian_evaluations: int
    model_evaluations: int  # operating points simulated (each one job)
    success: bool
    message: str
    options: FitOptions = field(default_factory=FitOptions)

    def value(self, name: str) -> FitParameter:
        return next(p for p in self.parameters if p.name == name)


def check_names(names: Sequence[str], ps: ParameterSet | None = None) -> list[str]:
    """The parameter names, checked (unknown: the closest known name is suggested)."""
    ps = ps or ParameterSet()
    out: list[str] = []
    for n in names:
        n = n.strip()
        if not n:
            continue
        if n not in ps.specs:
            close = difflib.get_close_matches(n, ps.specs, n=3, cutoff=0.5)
            hint = f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""
            raise FitError(
                f"unknown parameter '{n}'{hint}; the parameters are listed in model/parameters.yaml"
            )
        if n in out:
            raise FitError(f"parameter '{n}' is named twice")
        out.append(n)
    if not out:
        raise FitError("no parameter to fit: give --params NAME[,NAME...]")
    return out


class _Problem:
    """Residuals and Jacobian of the fit in scaled variables z, every model run via the executor."""

    def __init__(
        self,
        data: FitData,
        names: Sequence[str],
        executor: Executor,
        opts: FitOptions,
        progress: Callable[[str], None] | None,
    ) -> None:
        self.data, self.names, self.ex, self.opts = data, list(names), executor, opts
        self.progress = progress or (lambda s: None)
        specs = ParameterSet().specs
        self.specs = [specs[n] for n in self.names]
        self.start_si = np.array([getattr(data.params, n) for n in self.names])
        lo = np.array([s.to_si(s.lo) for s in self.specs])
        hi = np.array([s.to_si(s.hi) for s in self.specs])
        self.scale = np.where(self.start_si != 0, np.abs(self.start_si), hi - lo)
        self.lb, self.ub = lo / self.scale, hi / self.scale
        self.cache: dict[bytes, np.ndarray] = {}
        self.flows: dict[bytes, np.ndarray] = {}
        self.model_evaluations = 0
        self.residual_evaluations = 0
        self.jacobian_evaluations = 0
        self.channels = tuple(opts.waveform_channels) if opts.waveforms else ()
        q = np.array([s.measured_flow_lpm for s in data.steps])
        self.flow_norm = float(np.linalg.norm(q))

    def params_at(self, z: np.ndarray) -> Params:
        si = np.clip(z * self.scale, self.lb * self.scale, self.ub * self.scale)
        return self.data.params.replace(**{n: float(v) for n, v in zip(self.names, si)})

    def describe(self, z: np.ndarray) -> str:
        return ", ".join(
            f"{s.name} = {s.from_si(v):.6g}{'' if s.unit == '1' else ' ' + s.unit}"
            for s, v in zip(self.specs, z * self.scale)
        )

    def _residual(self, step: FitStep, out: dict[str, Any]) -> list[float]:
        r = [out["flow_lpm"] - step.measured_flow_lpm]
        res = out.get("waves")
        for k, wave in enumerate(step.waves):
            if res is None:
                r.extend([math.nan] * wave.t_s.size)
                continue
            weight = abs(step.measured_flow_lpm) / (wave.ptp * math.sqrt(wave.t_s.size))
            r.extend((res[k] * weight).tolist())
        return r

    def evaluate(self, zs: Sequence[np.ndarray], desc: str) -> list[np.ndarray]:
        """Residual vectors at each z; all missing model runs in one executor call."""
        keys = [np.asarray(z, dtype=float).tobytes() for z in zs]
        todo = [k for i, k in enumerate(keys) if k not in self.cache and k not in keys[:i]]
        jobs: list[FitJob] = []
        for k in todo:
            p = self.params_at(np.frombuffer(k))
            jobs.extend(
                FitJob(
                    Job(p, s.conditions, rtol=self.opts.rtol),
                    s.waves if self.opts.waveforms else (),
                )
                for s in self.data.steps
            )
        outs = self.ex.map(run_fit_job, jobs, desc=desc)
        self.model_evaluations += len(jobs)
        n = len(self.data.steps)
        for j, k in enumerate(todo):
            chunk = outs[j * n : (j + 1) * n]
            self.flows[k] = np.array([o["flow_lpm"] for o in chunk])
            self.cache[k] = np.array(
                [x for s, o in zip(self.data.steps, chunk) for x in self._residual(s, o)]
            )
        return [self.cache[k] for k in keys]

    def flows_at(self, z: np.ndarray) -> np.ndarray:
        self.evaluate([z], "model")
        return self.flows[np.asarray(z, dtype=float).tobytes()]

    def fun(self, z: np.ndarray) -> np.ndarray:
        self.residual_evaluations += 1
        r = self.evaluate([z], "residuals")[0]
        if np.all(np.isfinite(r)):
            self.progress(
                f"  evaluation {self.residual_evaluations}: cost {0.5 * r @ r:.6g} "
                f"(L/min)^2 at {self.describe(z)}"
            )
        else:
            self.progress(
                f"  evaluation {self.residual_evaluations}: the model failed at "
                f"{self.describe(z)} (the optimiser takes a shorter step)"
            )
        return r

    def steps_for(self, z: np.ndarray) -> np.ndarray:
        h = self.opts.fd_rel_step * np.maximum(np.abs(z), 1e-3)
        return np.where(z + h > self.ub, -h, h)

    def jac(self, z: np.ndarray) -> np.ndarray:
        self.jacobian_evaluations += 1
        h = self.steps_for(z)
        zs = [z] + [z + h[j] * np.eye(z.size)[j] for j in range(z.size)]
        rs = self.evaluate(zs, "jacobian")
        r0 = rs[0]
        J = np.column_stack([(rs[j + 1] - r0) / h[j] for j in range(z.size)])
        bad = [self.names[j] for j in range(z.size) if not np.all(np.isfinite(J[:, j]))]
        if bad:
            raise FitError(
                f"the model failed near {self.describe(z)} while differencing "
                f"{', '.join(bad)}; narrow the parameter's range or fit fewer"
            )
        if self.jacobian_evaluations == 1:
            self.check_identifiable(J)
        self.progress(
            f"iteration {self.jacobian_evaluations}: cost {0.5 * r0 @ r0:.6g} (L/min)^2, "
            f"{self.describe(z)}"
        )
        return J

    def check_identifiable(self, J: np.ndarray) -> None:
        # a parameter whose +1 % moves no flow by more than 1e-6 of the flows (10 x the FD
        # noise floor measured above): the fit is singular in it
        tiny = 1e-4 * self.flow_norm
        dead = [self.names[j] for j in range(J.shape[1]) if np.linalg.norm(J[:, j]) <= tiny]
        if dead:
            raise FitError(
                f"{', '.join(dead)} {'does' if len(dead) == 1 else 'do'} not influence "
                f"the {'flows' if not self.channels else 'flows or waveforms'} of these "
                f"steps: the Jacobian is singular in {'it' if len(dead) == 1 else 'them'} "
                f"(a change of {100 * self.opts.fd_rel_step:g} % changes no residual by "
                f"more than 1e-6 of the flows); leave {'it' if len(dead) == 1 else 'them'} out"
            )
        Jn = J / np.linalg.norm(J, axis=0)
        sv = np.linalg.svd(Jn, compute_uv=False)
        if sv[-1] < 1e-6 * sv[0]:
            raise FitError(
                f"{', '.join(self.names)} cannot be told apart at these steps (their "
                f"Jacobian columns are nearly parallel, condition {sv[0] / sv[-1]:.3g}); "
                f"fit fewer or add steps that separate them"
            )


def _start(prob: _Problem, p: int) -> tuple[np.ndarray, np.ndarray]:
    """The starting point z0 (inside the bounds) and its residuals, checked usable."""
    z0 = np.clip(prob.start_si / prob.scale, prob.lb, prob.ub)
    r0 = prob.evaluate([z0], "model")[0]  # cached: least_squares starts here too
    if not np.all(np.isfinite(r0)):
        raise FitError(f"the model fails at the starting parameters ({prob.describe(z0)})")
    if r0.size < p:
        raise FitError(f"{r0.size} residual(s) for {p} parameters: fewer steps than parameters")
    return z0, r0


def _solve(prob: _Problem, z0: np.ndarray, options: FitOptions) -> OptimizeResult:
    """scipy.optimize.least_squares from z0 (trust region reflective, within the bounds)."""
    from scipy.optimize import least_squares

    return least_squares(
        prob.fun,
        z0,
        jac=prob.jac,
        bounds=(prob.lb, prob.ub),
        method="trf",
        x_scale=1.0,
        xtol=options.xtol,
        ftol=options.ftol,
        gtol=1e-10,
        max_nfev=options.max_evaluations,
    )


def _covariance(J: np.ndarray, r: np.ndarray, p: int) -> tuple[float, np.ndarray, np.ndarray]:
    """s^2 = SSR/(n - p), the standard errors in z and the correlation matrix, from
    cov = s^2 (J^T J)^-1."""
    dof = r.size - p
    s2 = float(r @ r) / dof if dof > 0 else math.nan
    try:
        cov_z = s2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov_z = np.full((p, p), math.inf)
    sd_z = np.sqrt(np.abs(np.diag(cov_z)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov_z / np.outer(sd_z, sd_z)
    return s2, sd_z, corr


def _fit_parameters(prob: _Problem, params: Params, sd_z: np.ndarray) -> tuple[FitParameter, ...]:
    """Each fitted parameter's start, value and standard error, in its unit."""
    return tuple(
        FitParameter(
            name=s.name,
            unit=s.unit,
            start=float(s.from_si(v0)),
            fitted=float(s.from_si(getattr(params, s.name))),
            std_error=float(s.from_si(sd * sc)),
            lo=s.lo,
            hi=s.hi,
        )
        for s, v0, sd, sc in zip(prob.specs, prob.start_si, sd_z, prob.scale)
    )


def fit(
    data: FitData,
    names: Sequence[str],
    executor: Executor,
    options: FitOptions = FitOptions(),
    progress: Callable[[str], None] | None = None,
) -> FitResult:
    """Identify `names` from the recorded steps (see the module docstring for the method)."""
    names = check_names(names)
    p = len(names)
    prob = _Problem(data, names, executor, options, progress)
    z0, r0 = _start(prob, p)
    res = _solve(prob, z0, options)
    z = res.x
    r = prob.evaluate([z], "model")[0]
    s2, sd_z, corr = _covariance(res.jac, r, p)
    params = prob.params_at(z)
    q0, q1 = prob.flows_at(z0), prob.flows_at(z)
    steps = tuple(
        StepResidual(s.session, s.index, s.conditions, s.measured_flow_lpm, float(a), float(b))
        for s, a, b in zip(data.steps, q0, q1)
    )
    meas = np.array([s.measured_flow_lpm for s in data.steps])
    rms = lambda q: float(np.sqrt(np.mean((q - meas) ** 2)))  # noqa: E731
    return FitResult(
        parameters=_fit_parameters(prob, params, sd_z),
        correlation=tuple(tuple(float(x) for x in row) for row in corr),
        steps=steps,
        sessions=data.sessions,
        params=params,
        start_params=data.params,
        rms_before_lpm=rms(q0),
        rms_after_lpm=rms(q1),
        cost_before=0.5 * float(r0 @ r0),
        cost_after=0.5 * float(r @ r),
        n_residuals=int(r.size),
        dof=r.size - p,
        s2=s2,
        residual_evaluations=prob.residual_evaluations,
        jacobian_evaluations=prob.jacobian_evaluations,
        model_evaluations=prob.model_evaluations,
        success=bool(res.success),
        message=str(res.message),
        options=options,
    )
