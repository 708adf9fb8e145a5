"""The model's public face: conditions, drives, the stepping interface and the operating point.

    m = Model(load_params())
    s = m.start(Conditions(frequency_hz=225, vpp_v=6, bias_v=3, accumulator_pa=0.4e6, load_kg=0))
    s, r = m.advance(s, 0.010)              # 10 ms chunk; r.t, r["p_ch"], r.units["p_ch"]
    op = m.operating_point(Conditions(...)) # flow in L/min over whole pump cycles after the transient

Everything the CLI, the simulated plant, the live twin, the report and the fitter need goes through
`Model.start` / `Model.advance`.

The compiled kernel: `warm_up(progress)` compiles it (first run on a machine, `COLD_COMPILE_S`) or
loads it from numba's disk cache, reporting each function; `is_compiled()` says cheaply (no compile,
no load) whether that would be quick. A caller that has a user waiting announces the compile
before anything waits on it:

    if not is_compiled():
        print(f"compiling the model (first run on this machine, ~{COLD_COMPILE_S:.0f} s)...")
    warm_up()

`Model` calls `warm_up()` itself before its first integration, silently, so the kernel is always
compiled for its one signature, in one go, whichever thread gets there first.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable, Literal

import numpy as np
from numba import types as nt

from . import kernel as kn
from ._jit import (
    Entry,
    Progress,
    Source,
    Status,
    cache_dir,
    compile_entries,
    entry_status,
    jit_enabled,
    sources_fresh,
)
from .electromagnetic import anhysteretic_M
from .hydraulic import bulk_modulus
from .magnetoelastic import prestress, magnetostriction, magnetostrictive_force
from .params import Params

ABLATIONS: dict[str, int] = {
    "eddy": kn.F_EDDY,  # eddy current off: H follows N i /(k_f l_G) at once (eq 2, tau = 0)
    "inertance": kn.F_INERTANCE,  # fluid inertance off: resistive pipes (eqs 27, 32 without inertia)
    "bulk": kn.F_BULK,  # constant bulk modulus: beta_e at the accumulator pre-charge (eq 18)
    "prestress": kn.F_PRESTRESS,  # constant pre-stress: sigma = sig0 (eq 5)
}

SIGNAL_UNITS: dict[str, str] = {
    "U": "V",
    "i": "A",
    "H": "A/m",
    "M": "A/m",
    "lambda": "1",
    "sigma": "Pa",
    "x_p": "m",
    "p_ch": "Pa",
    "x_Ri": "m",
    "x_Ro": "m",
    "q_in": "m^3/s",
    "q_out": "m^3/s",
    "p_tl": "Pa",
    "p_th": "Pa",
    "p_h": "Pa",
    "p_l": "Pa",
    "p_acc": "Pa",
    "x_L": "m",
    "v_L": "m/s",
    "flow": "m^3/s",
    "beta_ch": "Pa",
}
from .units import M3S_TO_LPM  # noqa: E402 - the one definition (model/units.py)

# ---------------------------------------------------------------------------------------------
# Compiling.

_F = nt.float64
#: every compiled function the model calls from Python, with the types it passes: the kernel's
#: entries, then the stage functions `pack_params` and `initial_state` call (their compile is
#: part of the kernel's; listed so that warm_up loads them too and is_compiled covers them).
#: All are compiled from kn.SOURCES (the cache's stamp).
COMPILED: tuple[Entry, ...] = kn.ENTRIES + (
    Entry("anhysteretic_M", anhysteretic_M, (_F, _F, _F, _F)),
    Entry("prestress", prestress, (_F, _F, _F, _F, nt.boolean)),
    Entry("magnetostriction", magnetostriction, (_F, _F, _F, _F, _F, _F)),
    Entry("magnetostrictive_force", magnetostrictive_force, (_F, _F, _F)),
    Entry("bulk_modulus", bulk_modulus, (_F, _F, _F, _F, _F)),
)

#: wall seconds of a first compile (empty cache) to announce: benchmarks/compile.py measured
#: 4.6-6.5 s on a quiet 2-core machine, 7.9-12 s with both cores busy (load average 4.6) for the
#: single-step kernel; with stage 1 on its own steps (three more entries) warm_up took 26 s at
#: load average 7-10 where the single-step kernel took 10.9 s at 10-12 (not measured quiet)
COLD_COMPILE_S = 20.0


@dataclass(frozen=True)
class CompileStatus:
    """Where each compiled function of the model is (see `model._jit.entry_status`)."""

    jit_enabled: bool
    cache_dir: str | None
    functions: dict[str, Status]

    @property
    def missing(self) -> tuple[str, ...]:
        """The functions `warm_up` would have to compile (not cached, or cached from other
        sources)."""
        return tuple(k for k, v in self.functions.items() if v in ("missing", "stale"))

    @property
    def ready(self) -> bool:
        """Nothing to compile: every function is in memory or in the disk cache."""
        return not self.missing


@dataclass(frozen=True)
class WarmUp:
    """What `warm_up` did: how each function became ready, and the wall time it took."""

    sources: dict[str, Source]
    elapsed_s: float

    @property
    def compiled(self) -> tuple[str, ...]:
        return tuple(k for k, v in self.sources.items() if v == "compiled")


def compile_status() -> CompileStatus:
    """Where the compiled model is, without compiling or loading anything (reads numba's cache
    index files: milliseconds)."""
    fresh = sources_fresh(COMPILED, kn.SOURCES)
    return CompileStatus(
        jit_enabled=jit_enabled(),
        cache_dir=cache_dir(COMPILED[0]),
        functions={e.name: entry_status(e, fresh) for e in COMPILED},
    )


def is_compiled() -> bool:
    """True if the model will run without compiling (in memory, or cached on disk for this
    machine and this version of the source and of numba); False means a first compile of about
    `COLD_COMPILE_S` is ahead."""
    return compile_status().ready


_warm = False


def warm_up(progress: Callable[[Progress], None] | None = None) -> WarmUp:
    """Compile the model's kernel (or load it from the disk cache) now, reporting each function
    to `progress` as it starts and ends (`model._jit.Progress`: name, index of total, source,
    elapsed seconds). Safe from any thread; a second call finds everything in memory. Numba
    writes each function's cache as its compile ends, so a process that exits right after this
    leaves the cache behind."""
    global _warm
    t0 = time.perf_counter()
    sources = compile_entries(COMPILED, kn.SOURCES, progress)
    _warm = True
    return WarmUp(
        sources=dict(zip((e.name for e in COMPILED), sources)), elapsed_s=time.perf_counter() - t0
    )


def _ensure_warm() -> None:
    if not _warm:
        warm_up()


class ModelError(RuntimeError):
    """The integration failed (too many steps, step underflow or a non-finite state)."""


@dataclass(frozen=True)
class Conditions:
    """An operating point. Pressures gauge [Pa]; the sine drive of the paper's experiments."""

    frequency_hz: float = 225.0
    vpp_v: float = 6.0
    bias_v: float = 3.0
    accumulator_pa: float = 0.4e6
    load_kg: float = 0.0

    def __post_init__(self):
        for name, lo, hi in (
            ("frequency_hz", 0.0, 20_000.0),
            ("vpp_v", 0.0, 100.0),
            ("bias_v", -100.0, 100.0),
            ("accumulator_pa", 0.0, 50e6),
            ("load_kg", 0.0, 1000.0),
        ):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(
                    f"condition {name} = {v!r} is outside the allowed range {lo:g} to {hi:g}"
                )


@dataclass(frozen=True)
class SineDrive:
    """U(t) = bias + Vpp/2 sin(2 pi f t + phase) [V]. A generator that changes frequency mid-run
    keeps its phase continuous by choosing `phase_rad`."""

    frequency_hz: float
    vpp_v: float
    bias_v: float
    phase_rad: float = 0.0


@dataclass(frozen=True)
class SampledDrive:
    """A voltage [V] or coil-current [A] waveform given as samples (linear between them)."""

    t_s: np.ndarray
    values: np.ndarray
    kind: Literal["voltage", "current"] = "voltage"

    def __post_init__(self):
        t = np.asarray(self.t_s, dtype=float)
        if t.ndim != 1 or t.shape != np.shape(self.values) or t.size < 1:
            raise ValueError("SampledDrive needs 1-D time and value arrays of the same length")
        if np.any(np.diff(t) <= 0):
            raise ValueError("SampledDrive times must increase strictly")


Drive = SineDrive | SampledDrive


def _drive_arrays(drive: Drive):
    if isinstance(drive, SineDrive):
        return (
            0,
            np.array([drive.frequency_hz, drive.vpp_v, drive.bias_v, drive.phase_rad]),
            np.empty(0),
            np.empty(0),
        )
    mode = 1 if drive.kind == "voltage" else 2
    return (
        mode,
        np.zeros(4),
        np.ascontiguousarray(drive.t_s, dtype=float),
        np.ascontiguousarray(drive.values, dtype=float),
    )


def pack_params(p: Params, cond: Conditions) -> np.ndarray:
    """The kernel's parameter vector: SI values and the derived constants of each equation."""
    A_th, A_r, A_tl = (math.pi * d * d / 4.0 for d in (p.D_th, p.D_r, p.D_tl))

    def inertance(length: float, A: float) -> float:  # eq 27
        return p.rho * length / A

    def laminar(length: float, A: float) -> float:  # eq 28
        return 8.0 * math.pi * p.mu_f * length / (A * A)

    def minor(A: float) -> float:  # eq 29 (sum of xi_i)
        return 0.5 * p.rho * p.xi_sum / (A * A)

    p0_abs = cond.accumulator_pa + p.p_atm
    v = dict(
        K=p.K,
        wn=2.0 * math.pi * p.fn_amp,
        zeta=p.zeta,
        T_lead=p.T_lead,
        H_per_A=p.N / (p.k_f * p.l_G),
        tau=p.tau_eddy,
        Ms=p.Ms,
        a=p.a_JA,
        alpha=p.alpha,
        c=p.c_JA,
        k=p.k_JA,
        lam_s=p.lam_s,
        sig0=p.sig0,
        sig_opt=p.sig_opt,
        sig_max=p.sig_max,
        A_G=p.A_G,
        E_G=p.E_G,
        m_pe=p.m_p + p.m_G / 3.0,
        c_pt=p.c_p + p.c_G,
        k_pt=p.k_d + p.k_s + p.k_G,  # eq 7
        A_p=p.A_p,
        L_p=p.L_p,
        beta_f=p.beta_f,
        dV_air=p.dV_air,
        p_atm=p.p_atm,
        p_min=p.p_min,
        beta_const=bulk_modulus(p0_abs, p.beta_f, p.dV_air, p.p_atm, p.p_min),
        c_d=p.c_d,
        w=p.w,
        A_port=p.A_port,
        rho=p.rho,
        p_tr=p.p_tr,
        m_R=p.m_R,
        c_R=p.c_R,
        k_R=p.k_R,
        A_R=p.A_R,
        k_seat=p.k_seat,
        c_seat=p.c_seat,
        V_tl=p.V_tl,
        V_th=p.V_th,
        I_tl=inertance(p.l_tl, A_tl),
        R_tl=laminar(p.l_tl, A_tl),
        K_tl=minor(A_tl),
        I_th=inertance(p.l_th, A_th),
        R_th=laminar(p.l_th, A_th),
        K_th=minor(A_th),
        I_r=inertance(p.l_r, A_r),
        R_r=laminar(p.l_r, A_r),
        K_r=minor(A_r),
        A_L=p.A_L,
        l_0=p.l_0,
        m_L=cond.load_kg + p.m_pist,
        c_L=p.c_L,
        F_s=p.F_s,
        v_min=p.v_min,
        g=p.g,
        V_g0=p.V_g0,
        p0_acc_abs=p0_abs,
        n_poly=p.n_poly,
    )
    for name in ("m_pe", "m_R", "I_tl", "I_th", "V_tl", "V_th"):
        v["inv_" + name] = 1.0 / v[name]
    assert tuple(v) == kn.P_NAMES
    return np.array([v[k] for k in kn.P_NAMES], dtype=float)


# absolute error scales per state (error is rtol * (|y| + scale))
_SCALE = np.array(
    [
        1.0,
        2e3,
        1e4,
        1e5,
        1e-5,
        1e-2,
        1e5,
        1e-5,
        1e-1,
        1e-5,
        1e-1,
        1e5,
        1e5,
        1e-5,
        1e-5,
        1e5,
        1e5,
        1e-3,
        1e-2,
    ]
)


@dataclass
class State:
    """The model's state between chunks. Treat as opaque; `advance` returns a new one."""

    t: float
    y: np.ndarray
    conditions: Conditions
    drive: Drive
    h: float = 1e-7
    steps: int = 0


@dataclass
class Result:
    """Samples of every state and derived signal on a time grid (SI, units in `units`)."""

    t: np.ndarray
    signals: dict[str, np.ndarray]
    states: np.ndarray
    units: dict[str, str] = field(default_factory=lambda: dict(SIGNAL_UNITS))
    steps: int = 0

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]


@dataclass(frozen=True)
class OperatingPoint:
    """Summary of a steady run. Flow averaged over whole pump cycles after the start-up transient."""

    conditions: Conditions
    flow_lpm: float
    flow_drift_pct: float  # second half minus first half of the window, % of the mean flow
    settle_s: float
    window_s: float
    cycles: int
    p_ch_mean_pa: float
    p_ch_peak_pa: float
    p_h_mean_pa: float
    p_h_peak_pa: float
    p_acc_mean_pa: float
    x_p_pp_m: float  # pump piston stroke, peak to peak
    i_peak_a: float
    steps: int
    ablations: tuple[str, ...] = ()

    def as_dict(self) -> dict:
        c = self.conditions
        return {
            "frequency_hz": c.frequency_hz,
            "vpp_v": c.vpp_v,
            "bias_v": c.bias_v,
            "accumulator_mpa": c.accumulator_pa / 1e6,
            "load_kg": c.load_kg,
            "flow_lpm": self.flow_lpm,
            "flow_drift_pct": self.flow_drift_pct,
            "steady": bool(abs(self.flow_drift_pct) < 2.0 or abs(self.flow_lpm) < 0.02),
            "settle_s": self.settle_s,
            "window_s": self.window_s,
            "cycles": self.cycles,
            "p_ch_mean_mpa": self.p_ch_mean_pa / 1e6,
            "p_ch_peak_mpa": self.p_ch_peak_pa / 1e6,
            "p_h_mean_mpa": self.p_h_mean_pa / 1e6,
            "p_h_peak_mpa": self.p_h_peak_pa / 1e6,
            "p_acc_mean_mpa": self.p_acc_mean_pa / 1e6,
            "x_p_pp_um": self.x_p_pp_m * 1e6,
            "i_peak_a": self.i_peak_a,
            "integrator_steps": self.steps,
            "ablations": list(self.ablations),
        }


class Model:
    """The MEHA model with fixed parameters and ablation switches.

    rtol: the integrator's relative tolerance (the flow is converged to 0.5 % at the default; see
    benchmarks/model_speed.py).
    """

    def __init__(
        self,
        params: Params,
        ablate: Iterable[str] = (),
        rtol: float = 1e-3,
        max_steps_per_s: int = 5_000_000,
    ):
        self.params = params
        self.ablations = tuple(sorted(set(ablate)))
        unknown = set(self.ablations) - set(ABLATIONS)
        if unknown:
            raise ValueError(
                f"unknown ablation(s) {sorted(unknown)}; allowed: {', '.join(ABLATIONS)}"
            )
        self.flags = kn.F_ALL
        for a in self.ablations:
            self.flags &= ~ABLATIONS[a]
        self.rtol = float(rtol)
        self.max_steps_per_s = max_steps_per_s
        self._P_cache: dict[Conditions, np.ndarray] = {}

    # -- helpers --
    def _P(self, cond: Conditions) -> np.ndarray:
        P = self._P_cache.get(cond)
        if P is None:
            P = self._P_cache[cond] = pack_params(self.params, cond)
        return P

    def initial_state(self, cond: Conditions, drive: Drive, t0: float = 0.0) -> np.ndarray:
        """The bias equilibrium (ERRATA 'Bias offset'): current, field and magnetisation at the
        drive's value at t0 (anhysteretic), pressures at the accumulator pre-charge, the high side
        holding the load, the pump piston and the reeds in force balance, nothing moving."""
        _ensure_warm()
        p = self.params
        P = self._P(cond)
        mode, dpar, ts, us = _drive_arrays(drive)
        y = np.zeros(kn.N_STATES)
        if mode == 2:
            i0 = float(np.interp(t0, ts, us))
        else:
            U0 = float(kn.drive_voltage(t0, mode, dpar, ts, us))
            y[kn.XA] = p.K * U0
            i0 = y[kn.XA]
        H0 = P[kn.P_HA] * i0
        y[kn.HH] = H0
        y[kn.MM] = anhysteretic_M(H0, p.Ms, p.a_JA, p.alpha)
        p0 = cond.accumulator_pa
        m_L = P[kn.P_ML]
        p_h0 = p0 + m_L * p.g / p.A_L
        y[kn.PCH] = y[kn.PTL] = y[kn.PACC] = p0
        y[kn.PTH] = y[kn.PH] = p_h0
        sigma = prestress(p0, p.sig0, p.A_p, p.A_G, (self.flags & kn.F_PRESTRESS) != 0)
        lam = magnetostriction(y[kn.MM], p.Ms, p.lam_s, sigma, p.sig_opt, p.sig_max)
        y[kn.XP] = (magnetostrictive_force(lam, p.A_G, p.E_G) - p0 * p.A_p) / P[kn.P_KPT]
        y[kn.XRO] = (p0 - p_h0) * p.A_R / (p.k_R + p.k_seat)  # outlet reed pressed on its seat
        return y

    def start(self, cond: Conditions, drive: Drive | None = None, t0: float = 0.0) -> State:
        drive = drive or SineDrive(cond.frequency_hz, cond.vpp_v, cond.bias_v)
        return State(t=t0, y=self.initial_state(cond, drive, t0), conditions=cond, drive=drive)

    def advance(
        self,
        state: State,
        t_until: float,
        t_out: np.ndarray | None = None,
        drive: Drive | None = None,
        signals: bool = True,
    ) -> tuple[State, Result]:
        """Integrate from state.t to t_until with `drive` (default: the state's own drive).

        t_out: the output grid (default: 10 kHz from state.t to t_until); times outside
        [state.t, t_until] are not filled. Returns the new state and the samples.
        """
        _ensure_warm()
        drive = drive or state.drive
        if t_out is None:
            n = max(2, int(round((t_until - state.t) * 10_000)) + 1)
            t_out = np.linspace(state.t, t_until, n)
        t_out = np.ascontiguousarray(t_out, dtype=float)
        mode, dpar, ts, us = _drive_arrays(drive)
        P = self._P(state.conditions)
        y = state.y.copy()
        Y = np.full((t_out.size, kn.N_STATES), np.nan)
        max_steps = int(self.max_steps_per_s * max(t_until - state.t, 1e-3)) + 10_000
        h, steps, rej, status = kn.integrate(
            y,
            state.t,
            float(t_until),
            t_out,
            Y,
            P,
            self.flags,
            mode,
            dpar,
            ts,
            us,
            self.rtol,
            _SCALE,
            state.h,
            max_steps,
        )
        if status:
            why = {1: "too many steps", 2: "step size underflow", 3: "non-finite state"}[status]
            raise ModelError(
                f"integration failed at t = {state.t:.6f}..{t_until:.6f} s: {why} "
                f"(conditions {state.conditions})"
            )
        new = State(
            t=float(t_until),
            y=y,
            conditions=state.conditions,
            drive=drive,
            h=h,
            steps=state.steps + steps,
        )
        sig: dict[str, np.ndarray] = {}
        if signals:
            obs = np.full((t_out.size, kn.N_OBS), np.nan)
            ok = ~np.isnan(Y[:, 0])
            if ok.any():
                obs_ok = np.empty((int(ok.sum()), kn.N_OBS))
                kn.observe_all(
                    t_out[ok],
                    np.ascontiguousarray(Y[ok]),
                    P,
                    self.flags,
                    mode,
                    dpar,
                    ts,
                    us,
                    obs_ok,
                )
                obs[ok] = obs_ok
            sig = {name: obs[:, q] for q, name in enumerate(kn.OBS_NAMES)}
        return new, Result(t=t_out, signals=sig, states=Y, steps=steps)

    # -- operating point --
    @staticmethod
    def default_timing(frequency_hz: float) -> tuple[float, float]:
        """(settle, window) [s]: at least 0.15 s / 15 cycles of settling and 0.1 s / 10 whole
        cycles of averaging."""
        if frequency_hz <= 0:
            return 0.15, 0.1
        period = 1.0 / frequency_hz
        settle = max(0.15, 15 * period)
        window = math.ceil(max(0.1, 10 * period) / period) * period
        return settle, window

    def operating_point(
        self, cond: Conditions, settle_s: float | None = None, window_s: float | None = None
    ) -> OperatingPoint:
        d_settle, d_window = self.default_timing(cond.frequency_hz)
        settle = d_settle if settle_s is None else float(settle_s)
        window = d_window if window_s is None else float(window_s)
        f = cond.frequency_hz
        if f > 0:
            period = 1.0 / f
            settle = math.ceil(settle / period - 1e-9) * period  # start on a cycle boundary
            cycles = max(2, int(round(window / period)))
            cycles += cycles % 2  # even, to split in halves
            window = cycles * period
            per_cycle = max(40, int(math.ceil(20_000 * period)))
            t_out = settle + np.arange(cycles * per_cycle + 1) * (period / per_cycle)
        else:
            cycles = 0
            t_out = np.linspace(settle, settle + window, 2001)
        s = self.start(cond)
        s, _ = self.advance(s, settle, t_out=np.array([settle]), signals=False)
        s, r = self.advance(s, float(t_out[-1]), t_out=t_out)
        x_L = r["x_L"]
        A_L = self.params.A_L
        mid = len(t_out) // 2
        flow = A_L * (x_L[-1] - x_L[0]) / (t_out[-1] - t_out[0])  # exact mean of A_L v_L
        f1 = A_L * (x_L[mid] - x_L[0]) / (t_out[mid] - t_out[0])
        f2 = A_L * (x_L[-1] - x_L[mid]) / (t_out[-1] - t_out[mid])
        drift = 100.0 * (f2 - f1) / abs(flow) if abs(flow) > 1e-12 else 0.0
        return OperatingPoint(
            conditions=cond,
            flow_lpm=float(flow * M3S_TO_LPM),
            flow_drift_pct=float(drift),
            settle_s=settle,
            window_s=window,
            cycles=cycles,
            p_ch_mean_pa=float(np.mean(r["p_ch"])),
            p_ch_peak_pa=float(np.max(r["p_ch"])),
            p_h_mean_pa=float(np.mean(r["p_h"])),
            p_h_peak_pa=float(np.max(r["p_h"])),
            p_acc_mean_pa=float(np.mean(r["p_acc"])),
            x_p_pp_m=float(np.ptp(r["x_p"])),
            i_peak_a=float(np.max(np.abs(r["i"]))),
            steps=s.steps,
            ablations=self.ablations,
        )

    def simulate(
        self,
        cond: Conditions,
        duration_s: float,
        t_out: np.ndarray | None = None,
        drive: Drive | None = None,
    ) -> Result:
        """One run from the bias equilibrium to duration_s."""
        s = self.start(cond, drive)
        _, r = self.advance(s, duration_s, t_out=t_out)
        return r
