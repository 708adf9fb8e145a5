"""What limits the full model's step: the stiff modes along one pump cycle. Prints one JSON object.

    python benchmarks/model_stiffness.py [--frequency-hz 225] [--windows 20] [--samples 4]

At the benchmark's operating point of benchmarks/model_speed.py (default 225 Hz / 6 Vpp / 3 V /
0.4 MPa / free load), after --settle-s of running, one pump cycle is cut into --windows equal
windows. For each window:

- steps: the kernel's accepted steps of the hydraulic stages in it (each window integrated on its
  own, so every window ends a step: ~13 % more than a free run at 20 windows) and mean_step_us;
- at --samples instants in it: the eigenvalues of a central finite-difference Jacobian of the
  hydraulic stages (states x_p..v_L, the magnetisation held: stage 1 has steps of its own) with
  |lambda| above --min-abs-lambda, each with its frequency, damping ratio and the states that
  carry it (participation factors |l_k r_k| of its left and right eigenvectors, largest first);
- h_abs_lambda_max: mean step times the largest |lambda| seen in the window (classic RK4 is
  stable up to 2.65-2.9 along the directions of these eigenvalues, 93-160 degrees: near that,
  the step is bound by stability; well below it, by accuracy);
- rk4_accuracy_step_us: the step at which the kernel's error estimate of one RK4 step (rtol and
  scales of the model, hydraulic states; the largest over the sampled instants) would reach 1 if
  it grew as h^4 from its value at the mean step: what the step could be were it bound by
  accuracy alone; steps_per_cycle_if_accuracy_bound sums the windows so (a ceiling for any
  stiffness-aware step with RK4's accuracy per step);
- rk4_accuracy_step_unseated_us: the same without a seated reed's two states (pressed into its
  seat a reed is a linear, damped oscillator driven by its pressure difference that moves nothing
  else: a step could integrate it exactly); steps_per_cycle_if_accuracy_bound_unseated likewise;
- error_carried_by: the states whose terms make up that error estimate at the mean step (their
  shares of its square, summed over the sampled instants, largest first);
- the reed openings x_Ri, x_Ro at the window's start (negative: pressed into the seat).
"""

from __future__ import annotations

import argparse
import json
import os

os.environ.setdefault("NUMBA_NUM_THREADS", "1")


def jacobian(f, t: float, y, scale, lo: int):
    """Central differences of f(t, y)[lo:] over y[lo:], steps 1e-7 (|y_q| + scale_q)."""
    import numpy as np

    n = y.size - lo
    J = np.empty((n, n))
    for c in range(n):
        d = 1e-7 * (abs(y[lo + c]) + scale[lo + c])
        yp, ym = y.copy(), y.copy()
        yp[lo + c] += d
        ym[lo + c] -= d
        J[:, c] = (f(t, yp)[lo:] - f(t, ym)[lo:]) / (2 * d)
    return J


def rk4_error(f, t: float, y, h: float, rtol: float, scale, lo: int):
    """The squared terms, state by state (y[lo:]), of the kernel's error norm of one RK4 step
    with its FSAL estimate (the norm: the root of their mean)."""
    import numpy as np

    k1 = f(t, y)
    k2 = f(t + h / 2, y + h / 2 * k1)
    k3 = f(t + h / 2, y + h / 2 * k2)
    k4 = f(t + h, y + h * k3)
    y4 = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    k5 = f(t + h, y4)
    r = (h / 6 * (k4 - k5) / (rtol * (np.maximum(abs(y), abs(y4)) + scale)))[lo:]
    return r * r


def modes(J, names: tuple[str, ...], min_abs: float) -> list[dict]:
    """The eigenvalues of J above min_abs (one of each conjugate pair) and their states."""
    import numpy as np
    from scipy.linalg import eig

    w, vl, vr = eig(J, left=True, right=True)
    out = []
    for i in np.argsort(-np.abs(w)):
        lam = complex(w[i])
        if abs(lam) < min_abs or lam.imag < 0:
            continue
        p = np.abs(vl[:, i].conj() * vr[:, i])
        p /= p.sum()
        top = {names[q]: round(float(p[q]), 2) for q in np.argsort(-p)[:3] if p[q] >= 0.05}
        out.append(
            {
                "re_per_s": round(lam.real),
                "im_per_s": round(lam.imag),
                "f_hz": round(lam.imag / (2 * np.pi)),
                "zeta": round(-lam.real / abs(lam), 3),
                "states": top,
            }
        )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frequency-hz", type=float, default=225.0)
    ap.add_argument("--settle-s", type=float, default=0.1)
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--samples", type=int, default=4, help="Jacobians per window")
    ap.add_argument("--min-abs-lambda", type=float, default=3e4, help="1/s")
    a = ap.parse_args()

    import numpy as np

    import model
    from model import Conditions, Model, load_params
    from model import kernel as kn
    from model.simulate import _SCALE, _drive_arrays

    model.warm_up()
    c = Conditions(frequency_hz=a.frequency_hz, vpp_v=6, bias_v=3, accumulator_pa=0.4e6, load_kg=0)
    m = Model(load_params())
    s = m.start(c)
    s, _ = m.advance(s, a.settle_s, t_out=np.array([a.settle_s]), signals=False)
    P = m._P(c)
    mode, dpar, ts, us = _drive_arrays(s.drive)
    no_obs = np.empty(0)

    def f(t: float, y: np.ndarray) -> np.ndarray:
        dy = np.zeros(kn.N_STATES)
        kn.rhs(t, y, P, m.flags, mode, dpar, ts, us, dy, no_obs)
        return dy

    names = kn.STATE_NAMES[kn.XP :]

    def free(y: np.ndarray) -> np.ndarray:
        """The hydraulic states but a seated reed's (x_R < 0: no flow, nothing else moved by it)."""
        keep = np.ones(y.size - kn.XP, bool)
        for x, v in ((kn.XRI, kn.VRI), (kn.XRO, kn.VRO)):
            if y[x] < 0.0:
                keep[[x - kn.XP, v - kn.XP]] = False
        return keep

    width = 1.0 / a.frequency_hz / a.windows
    rows = []
    for k in range(a.windows):
        t_w = s.t + (np.arange(a.samples) + 0.5) * width / a.samples
        s2, r = m.advance(s, s.t + width, t_out=t_w, signals=False)
        steps = s2.steps - s.steps
        found = []
        for t_j, y_j in zip(t_w, r.states):
            J = jacobian(f, float(t_j), y_j, _SCALE, kn.XP)
            found.append(modes(J, names, a.min_abs_lambda))
        lam_max = max(
            (abs(complex(d["re_per_s"], d["im_per_s"])) for fs in found for d in fs), default=0.0
        )
        h = width / max(steps, 1)
        sq = [rk4_error(f, float(t), y, h, m.rtol, _SCALE, kn.XP) for t, y in zip(t_w, r.states)]
        e = max(float(np.sqrt(np.mean(x))) for x in sq)
        e_free = max(float(np.sqrt(np.mean(x[free(y)]))) for x, y in zip(sq, r.states))
        share = np.sum(sq, axis=0) / np.sum(sq)
        rows.append(
            {
                "window": k,
                "x_Ri_um": round(float(s.y[kn.XRI]) * 1e6, 1),
                "x_Ro_um": round(float(s.y[kn.XRO]) * 1e6, 1),
                "steps": steps,
                "mean_step_us": round(h * 1e6, 2),
                "h_abs_lambda_max": round(h * lam_max, 2),
                "rk4_accuracy_step_us": round(h * 1e6 * max(e, 1e-12) ** -0.25, 1),
                "rk4_accuracy_step_unseated_us": round(h * 1e6 * max(e_free, 1e-12) ** -0.25, 1),
                "error_carried_by": {
                    names[q]: round(float(share[q]), 2) for q in np.argsort(-share)[:3]
                },
                "modes": found,
            }
        )
        s = s2
    total = sum(r["steps"] for r in rows)

    # the steps per cycle were every window's step the smaller of its mean step and its accuracy
    # bound's (an optimistic ceiling for any stiffness-aware step of RK4's accuracy)
    def ceiling(key: str) -> int:
        return round(sum(r["steps"] * min(1.0, r["mean_step_us"] / r[key]) for r in rows))

    print(
        json.dumps(
            {
                "conditions": {
                    "frequency_hz": a.frequency_hz,
                    "vpp_v": 6,
                    "bias_v": 3,
                    "accumulator_mpa": 0.4,
                    "load_kg": 0,
                },
                "rtol": m.rtol,
                "load_average": os.getloadavg()[0],
                "steps_per_cycle_windowed": total,
                "steps_per_s_windowed": total * a.frequency_hz,
                "steps_per_cycle_if_accuracy_bound": ceiling("rk4_accuracy_step_us"),
                "steps_per_cycle_if_accuracy_bound_unseated": ceiling(
                    "rk4_accuracy_step_unseated_us"
                ),
                "windows": rows,
            },
            indent=1,
        )
    )


if __name__ == "__main__":
    main()
