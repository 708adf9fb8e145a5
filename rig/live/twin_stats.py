"""The twin's pure functions: the measure window in whole pump cycles, the phase and amplitude of
a signal's fundamental, a channel's residual statistics (rig.live.twin uses them, and the
offline report), and the flow meter's first-order lag."""

from __future__ import annotations

import math

import numpy as np


def cycle_window(t0: float, t1: float, frequency_hz: float) -> tuple[float, float, int]:
    """The longest stretch of whole pump cycles inside [t0, t1] (ending at t1)."""
    if frequency_hz <= 0:
        return t0, t1, 0
    period = 1.0 / frequency_hz
    n = int(math.floor((t1 - t0) / period + 1e-9))
    return t1 - n * period, t1, n


def fundamental_phase(t: np.ndarray, y: np.ndarray, f: float) -> tuple[float, float]:
    """Least-squares fit y = a + b sin(wt) + c cos(wt): returns (phase, amplitude) of the
    fundamental, y ~ a + A sin(wt + phase)."""
    w = 2 * math.pi * f
    M = np.column_stack([np.ones_like(t), np.sin(w * t), np.cos(w * t)])
    (a, b, c), *_ = np.linalg.lstsq(M, y, rcond=None)
    return math.atan2(c, b), math.hypot(b, c)


def residual_stats(res: np.ndarray, measured: np.ndarray) -> dict[str, float]:
    """bias, RMSE, normalised RMSE (by the measured range) and R^2 of one channel."""
    ok = np.isfinite(res) & np.isfinite(measured)
    if ok.sum() < 2:
        return {
            "bias": float("nan"),
            "rmse": float("nan"),
            "nrmse": float("nan"),
            "r2": float("nan"),
            "n": int(ok.sum()),
        }
    r, m = res[ok], measured[ok]
    rmse = float(np.sqrt(np.mean(r**2)))
    rng = float(np.ptp(m))
    var = float(np.var(m))
    return {
        "bias": float(np.mean(r)),
        "rmse": rmse,
        "nrmse": rmse / rng if rng > 0 else float("nan"),
        "r2": 1.0 - float(np.mean(r**2)) / var if var > 0 else float("nan"),
        "n": int(ok.sum()),
    }


def first_order_lag(x: np.ndarray, a: float, y_prev: float) -> np.ndarray:
    """y[n] = (1 - a) x[n] + a y[n-1], y[-1] = y_prev: a first-order lag sampled at a fixed step
    (a = exp(-dt / tau)). The same operations, in the same order, as scipy.signal.lfilter([1 - a],
    [1, -a], x, zi=[a y_prev]) (its transposed direct form II), so the same numbers to the bit; a
    loop over the twin's 1 kHz samples costs less than importing scipy.signal in its process."""
    b0 = 1.0 - a
    out = np.empty(len(x))
    y = float(y_prev)
    for n, v in enumerate(x.tolist()):
        y = b0 * v + a * y
        out[n] = y
    return out
