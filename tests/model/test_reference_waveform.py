"""The integrator against a committed waveform: p_ch over four pump cycles at the benchmark's
operating point (225 Hz / 6 Vpp / 3 V / 0.4 MPa / free load), once from the bias equilibrium
(the start-up) and once after 0.2 s of running (what a settled run accumulates).

The reference (tests/model/data/reference_p_ch.npz) was computed with the integrator of commit
bbbeec2 (classic RK4 with an embedded third-order estimate, every state in one step) at
rtol 1e-7, where it is converged to better than 1e-5 of the waveform's peak-to-peak (rtol 1e-6
differs from it by 8e-6). Whatever integrator the kernel uses, at the model's default tolerance
it must stay within 0.1 % of the peak-to-peak of p_ch at every sample (issue 29; commit bbbeec2
itself was at 0.035 %).

The same for the no-inertance ablation (tests/model/data/reference_p_ch_no_inertance.npz, the
report's costliest variant), computed with the kernel of commit 5214c0d (its series flows solved by
bisection) at rtol 1e-6.

Regenerate (only with an integrator trusted at that tolerance): python
tests/model/test_reference_waveform.py [inertance]
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model import Conditions, Model, load_params

DATA = Path(__file__).parent / "data" / "reference_p_ch.npz"
#: the stored reference of each model variant (its ablations) and the tolerance it was made at
REFERENCES = {
    (): (DATA, 1e-7),
    ("inertance",): (Path(__file__).parent / "data" / "reference_p_ch_no_inertance.npz", 1e-6),
}
COND = Conditions(frequency_hz=225, vpp_v=6, bias_v=3, accumulator_pa=0.4e6, load_kg=0)
CYCLES, PER_CYCLE = 4, 200
WINDOWS_S = (0.0, 0.2)  # start of each window


def grid(t_start: float) -> np.ndarray:
    period = 1.0 / COND.frequency_hz
    return t_start + np.arange(CYCLES * PER_CYCLE + 1) * (period / PER_CYCLE)


def p_ch(model: Model, t_start: float) -> np.ndarray:
    t = grid(t_start)
    s = model.start(COND)
    if t_start > 0:
        s, _ = model.advance(s, t_start, t_out=np.array([t_start]), signals=False)
    _, r = model.advance(s, float(t[-1]), t_out=t)
    return np.asarray(r["p_ch"])


def deviation_pct(p: np.ndarray, ref: np.ndarray) -> float:
    """max |p - ref| over the window, in % of the reference's peak-to-peak."""
    return float(100.0 * np.max(np.abs(p - ref)) / np.ptp(ref))


def reference(ablate: tuple[str, ...] = ()) -> dict[float, np.ndarray]:
    d = np.load(REFERENCES[ablate][0])
    return {t0: d[f"p_ch_pa_from_{t0:g}_s"] for t0 in WINDOWS_S}


@pytest.mark.parametrize("ablate", list(REFERENCES))
@pytest.mark.parametrize("t_start", WINDOWS_S)
def test_default_tolerance_matches_the_reference_waveform_within_0_1_pct(t_start, ablate):
    ref = reference(ablate)[t_start]
    dev = deviation_pct(p_ch(Model(load_params(), ablate=ablate), t_start), ref)
    assert dev < 0.1, f"p_ch deviates {dev:.4f} % of its peak-to-peak from the reference"


@pytest.mark.parametrize("ablate", list(REFERENCES))
def test_reference_is_a_pumping_waveform(ablate):
    # guards the file itself: a flat or truncated reference would make the bound meaningless
    for t_start, ref in reference(ablate).items():
        assert ref.shape == grid(t_start).shape
        assert np.ptp(ref) > 0.3e6  # the chamber swings ~0.7 MPa at this point
        assert np.all(np.isfinite(ref))


if __name__ == "__main__":
    import sys

    which = tuple(sys.argv[1:])
    path, rtol = REFERENCES[which]
    tight = Model(load_params(), ablate=which, rtol=rtol)
    arrays = {f"p_ch_pa_from_{t0:g}_s": p_ch(tight, t0) for t0 in WINDOWS_S}
    np.savez_compressed(path, rtol=rtol, frequency_hz=225.0, **arrays)
    print({k: float(np.ptp(v)) for k, v in arrays.items()})
