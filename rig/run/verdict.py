"""The twin's verdict on a step (issue 26): a step whose measured flow is far from the model's, far
beyond what the measurement allows, is flagged, and a session holding such steps does not end a
plain `completed` (it ends `completed_model_disagrees`, `rig run` exits EXIT_MODEL_DISAGREES).

The band: |measured - model flow| (the twin's flow_error_lpm) <= band_pct % of max(|model flow|,
FLOW_FLOOR_LPM). The protocol's `residuals.verdict.flow_error_pct` sets it (null: the verdict is
not counted), else the rig file's `twin.flow_error_band_pct` (a bench whose model is known to be
off by more), else DEFAULT_FLOW_BAND_PCT (band_of). A step without the twin's result (the twin
did not catch up, or no twin) is n/a, never outside.

Why 25 %: on the simulated rig, where the plant and the twin share their model, the shipped
protocols' flow errors are within -0.90 .. +1.25 % (all 8 with the twin, --fast: 290 steps,
each with its result; the largest 0.14 of the band, the blocked 16 kg step; docs/sessions.md);
on a real bench the measured flow is A_L·dx_L/dt with A_L the calibrated effective area (a few %
[A]) and the model's calibration against the paper's figures is within ~10 % over the sweeps
[A]. 25 % leaves that margin twice over while an operator action not done stands far outside it:
a load left at 0 kg on a 12-14 kg step measured +580 to +787 % (issue 26). Beside the band, the step is judged
within its uncertainties (issue 28): E_n = (model - measured) / sqrt(U_meas^2 + U_model^2)
(ISO 13528), U_meas the measured flow's `flow_lpm_U` (rig.run.result_u), U_model the model
flow's from its parameters' uncertainty (rig.run.model_u); |E_n| <= 1: the model agrees within
uncertainty (`model_agrees`).

Which of the two judges (`residuals.verdict.criterion`): `band` (the default) the band above;
`en` the E_n (`agreement(r, "en")`): a step is outside when |E_n| > 1, and the band judges only a
step without an E_n (no U_meas: fewer than four whole cycles; no U_model: the model's uncertainty
could not be computed), so that such a step is still judged, never passed unseen. The summary's
`model_judged_en` says per step which one did (1 E_n, 0 the band, NaN n/a); `model_outside` is
the verdict either way, and decides `completed_model_disagrees`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from rig.protocol.schema import DEFAULT_FLOW_BAND_PCT

__all__ = [
    "FLOW_FLOOR_LPM",
    "VERDICT_UNITS",
    "band_of",
    "judge",
    "is_outside",
    "verdict_word",
    "AGREEMENT_UNITS",
    "agreement",
    "agreement_words",
    "CRITERIA",
    "judged_on_en",
]

#: below this model flow the band is taken of this flow instead (a blocked load's few mL/min
#: make any % meaningless; the step line gives the error in L/min there as well)
FLOW_FLOOR_LPM = 0.02

#: the summary's columns the verdict adds (with the twin): 1 outside / 0 inside / NaN n/a, and
#: the band it was judged against
VERDICT_UNITS: dict[str, str] = {
    "model_outside": "1",
    "model_band_pct": "%",
    "model_judged_en": "1",  # which criterion judged: 1 E_n, 0 the band, NaN n/a
}
#: `residuals.verdict.criterion`'s choices
CRITERIA = ("band", "en")


def band_of(
    protocol_band: float | None, protocol_set: bool, rig_band: float | None
) -> float | None:
    """The band in force: the protocol's `residuals.verdict.flow_error_pct` where it gives one
    (null: not counted), else the rig file's `twin.flow_error_band_pct`, else the default."""
    if protocol_set:
        return protocol_band
    return rig_band if rig_band is not None else DEFAULT_FLOW_BAND_PCT


def judge(r: Mapping[str, float], band_pct: float | None) -> dict[str, float]:
    """The verdict's columns for a step's results (the twin's among them)."""
    nan = math.nan
    if band_pct is None:
        return {"model_outside": nan, "model_band_pct": nan, "model_judged_en": nan}
    model, error = r.get("flow_model_lpm", nan), r.get("flow_error_lpm", nan)  # the twin's
    complete = r.get("model_complete", 0.0) >= 1.0
    if not (complete and math.isfinite(model) and math.isfinite(error)):
        return {"model_outside": nan, "model_band_pct": band_pct, "model_judged_en": nan}
    allowed = band_pct / 100.0 * max(abs(model), FLOW_FLOOR_LPM)
    outside = float(abs(error) > allowed)
    return {"model_outside": outside, "model_band_pct": band_pct, "model_judged_en": 0.0}


def is_outside(r: Mapping[str, float]) -> bool:
    return r.get("model_outside", math.nan) == 1.0


def verdict_word(r: Mapping[str, float]) -> str:
    """'ok', 'outside' or 'n/a' (no twin's result, or the verdict not counted)."""
    v = r.get("model_outside", math.nan)
    return "outside" if v == 1.0 else "ok" if v == 0.0 else "n/a"


#: the summary's columns (with a twin): U_model (k = 2), E_n, 1 agrees / 0 not / NaN n/a
AGREEMENT_UNITS: dict[str, str] = {"flow_model_lpm_U": "L/min", "flow_En": "1", "model_agrees": "1"}


def agreement(r: Mapping[str, float], criterion: str = "band") -> dict[str, float]:
    """E_n and the verdict on it from a step's results (measured and the twin's); criterion
    'en': the step's verdict (`model_outside`) is the E_n's where there is one (module
    docstring), else the band's as `judge` gave it."""
    nan = math.nan
    model, meas = r.get("flow_model_lpm", nan), r.get("flow_lpm", nan)
    complete = r.get("model_complete", 0.0) >= 1.0
    u2 = r.get("flow_lpm_U", nan) ** 2 + r.get("flow_model_lpm_U", nan) ** 2
    if not (complete and math.isfinite(model + meas + u2) and u2 > 0):
        return {"flow_En": nan, "model_agrees": nan}
    en = (model - meas) / math.sqrt(u2)
    out = {"flow_En": en, "model_agrees": float(abs(en) <= 1.0)}
    if criterion == "en":
        out.update(model_outside=float(abs(en) > 1.0), model_judged_en=1.0)
    return out


def judged_on_en(r: Mapping[str, float]) -> bool:
    return r.get("model_judged_en", math.nan) == 1.0


def agreement_words(r: Mapping[str, float]) -> str:
    """'E_n +0.42: agrees within uncertainty' / 'E_n -2.31: DISAGREES beyond uncertainty' / ''."""
    en = r.get("flow_En", math.nan)
    if not math.isfinite(en):
        return ""
    word = "agrees within uncertainty" if abs(en) <= 1.0 else "DISAGREES beyond uncertainty"
    return f"E_n {en:+.2f}: {word}"
