"""Measured values stored as the sensor's integer counts (layout 4, docs/sessions.md "Counts").

A CAN sensor's reading is an INT16 or INT32 count in its frame; the driver gives
`count * scale + offset` in float64 (drivers/canopen/sensors.py: the CiA 303-2 unit and
decimals, the step, the monitor's volts per count, times the rig file's calibration). Stored as a
float32 such a value is noise to deflate; its count, an integer that moves by a few steps a
sample, shuffles and deflates to about half as many bytes. So where the rig says a channel is
counts (`RigLike.quanta()`: channel -> (scale, offset)), its column in the table is an int32
count and the writer checks every sample: the count times scale plus offset, in float64, must
give the driver's value bit for bit. A sample that does not (NaN, ±inf, a value off the grid, a
count beyond int32) is stored in full in the column `<channel>:exact` (float64; 0.0 elsewhere)
with the count MISSING. `decode` is the one formula both sides use.
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Mapping

import numpy as np

#: the count of a sample stored in `<channel>:exact` instead
MISSING = np.iinfo(np.int32).min
_LIMIT = float(np.iinfo(np.int32).max)
#: the suffix of a counted channel's field of the samples that are not counts
EXACT = ":exact"
#: the root attribute that gives each counted channel's scale and offset (JSON)
QUANTA_ATTR = "quanta"
#: the twin's model of a counted channel is stored to 1/MODEL_SUBCOUNTS of a count or finer
MODEL_SUBCOUNTS = 64
#: the root attribute that gives each such model's step [its channel's units] (JSON)
MODEL_STEP_ATTR = "model_step"


def check_quanta(
    quanta: Mapping[str, tuple[float, float]] | None,
) -> dict[str, tuple[float, float]]:
    """channel -> (scale, offset) as floats; ValueError for a scale that is not finite and
    non-zero or an offset that is not finite."""
    out = {}
    for ch, q in (quanta or {}).items():
        scale, offset = (float(x) for x in q)
        if not (math.isfinite(scale) and scale != 0 and math.isfinite(offset)):
            raise ValueError(f"quanta[{ch!r}] = {q!r}: scale finite and non-zero, offset finite")
        out[str(ch)] = (scale, offset)
    return out


def decode(counts: np.ndarray, scale: float, offset: float) -> np.ndarray:
    """count x scale + offset, float64 (as the driver computes it)."""
    return counts.astype(np.float64) * scale + offset


def encode(v: np.ndarray, scale: float, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Values (float64) as (counts int32, exact float64): the count where decode gives the value
    back bit for bit, else MISSING with the value in exact."""
    with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
        c = np.rint((v - offset) / scale)
        fits = np.isfinite(c) & (np.abs(c) <= _LIMIT)
    ci = np.where(fits, c, 0.0).astype(np.int32)
    same = fits & (decode(ci, scale, offset).view(np.int64) == v.view(np.int64))
    if same.all():
        return ci, np.zeros(v.shape)
    return np.where(same, ci, MISSING).astype(np.int32), np.where(same, 0.0, v)


def values(counts: np.ndarray, exact: np.ndarray, scale: float, offset: float) -> np.ndarray:
    """The values a counted column holds (float64), as the driver gave them."""
    v = decode(counts, scale, offset)
    miss = counts == MISSING
    if miss.any():
        v[miss] = exact[miss]
    return v


def model_step(scale: float) -> float:
    """The step the twin's model of a channel counted in `scale` is stored to: the power of two
    at most |scale| / MODEL_SUBCOUNTS. Its multiples (below 2^24 steps) are float32 numbers
    with the low mantissa bits zero, which shuffle and deflate to ~20 % fewer bytes than the
    model's full float32 (docs/sessions.md "The model's step"); the value read back is within
    half a step (1/128 count or less) plus float32's rounding of the model the twin computed."""
    return 2.0 ** math.floor(math.log2(abs(scale) / MODEL_SUBCOUNTS))


def to_step(v: np.ndarray, step: float) -> np.ndarray:
    """v rounded to the nearest multiple of `step` (NaN and inf stay as they are)."""
    with np.errstate(invalid="ignore", over="ignore"):
        r = np.round(v / step) * step
    return np.where(np.isfinite(r), r, v)


def quanta_text(quanta: Mapping[str, tuple[float, float]]) -> str:
    """The root attribute: channel -> {"scale", "offset"} (JSON: floats round-trip exactly)."""
    return json.dumps({f: {"scale": s, "offset": o} for f, (s, o) in quanta.items()})


def quanta_of(attr: object) -> dict[str, tuple[float, float]]:
    """The attribute back: channel -> (scale, offset)."""
    text = attr.decode() if isinstance(attr, bytes) else str(attr)
    return {f: (float(d["scale"]), float(d["offset"])) for f, d in json.loads(text).items()}


def scale_attrs(
    quanta: Mapping[str, tuple[float, float]], modelled: Collection[str]
) -> dict[str, str]:
    """The root attributes of the counted channels: their scales and offsets (QUANTA_ATTR), and
    the step each one's model is stored to (MODEL_STEP_ATTR, for those `modelled`)."""
    out = {QUANTA_ATTR: quanta_text(quanta)} if quanta else {}
    steps = {c: model_step(q[0]) for c, q in quanta.items() if c in modelled}
    if steps:
        out[MODEL_STEP_ATTR] = json.dumps(steps)
    return out
