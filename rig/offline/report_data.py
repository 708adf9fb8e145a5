"""The offline report's typed data: its options, a step's measure window, residual statistics,
series and waveforms, the per-step, per-session and whole report (`Report`), and the vocabulary
the rest of the report shares (channels, setpoints, model variants).
"""

from __future__ import annotations

from drivers.channels import CHANNEL_UNITS as _CHANNEL_UNITS
from drivers.channels import MODEL_SIGNAL
from drivers.channels import RELATIVE as _RELATIVE

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.offline.executor import StepPoint

#: setpoints in the order a tie for the swept axis is broken
SETPOINTS = ("frequency_hz", "load_kg", "vpp_v", "accumulator_pa", "bias_v")
AXIS_LABELS = {
    "frequency_hz": "Frequency (Hz)",
    "load_kg": "Load (kg)",
    "vpp_v": "Driving voltage (Vpp)",
    "accumulator_pa": "Accumulator pressure (MPa)",
    "bias_v": "Bias voltage (V)",
}
#: residual channels (measured name: every channel held against a model signal) and the units of
#: each (the one table: drivers/channels.py)
CHANNELS = tuple(MODEL_SIGNAL)
CHANNEL_UNITS = {c: _CHANNEL_UNITS[c] for c in CHANNELS}
UNIT_KEY = {"Pa": "Pa", "A": "A", "m": "m", "m/s": "m_s", "m^3/s": "m3_s"}
RELATIVE = set(_RELATIVE)  # compared as displacement from the first sample
FLOW_METER_TAU_S = 0.05  # the flow meter's first-order lag (rig.live.twin.TwinCore default)
ERROR_MIN_LPM = 0.02  # no percentage error below this model flow
FULL, PARAMS = "full", "params"
VARIANT_LABELS = {
    FULL: "full model",
    "eddy": "no eddy current",
    "inertance": "no fluid inertance",
    "bulk": "constant bulk modulus",
    "prestress": "constant pre-stress",
    PARAMS: "model with --params",
}
HIDDEN_EVENTS = {"residual_windows"}  # bulky per-window rows (JSON, kept whole in the file)


class ReportError(RuntimeError):
    """A report cannot be made from these inputs; the message names the file and says why."""


@dataclass(frozen=True)
class Options:
    steps: tuple[int, ...] | None = None  # waveform steps; None: first, middle, last
    params_file: str | None = None
    ablations: bool = True


@dataclass(frozen=True)
class Window:
    """A step's measure window on the rig clock [s]; `estimated` when its end had to be guessed."""

    t0_s: float
    t1_s: float
    estimated: bool = False


@dataclass(frozen=True)
class Stats:
    """Residual statistics of one channel over some samples (SI units of the channel)."""

    units: str
    n: int
    bias: float
    rmse: float
    nrmse_pct: float
    r2: float

    def as_dict(self) -> dict[str, Any]:
        u = UNIT_KEY.get(self.units, self.units.replace("/", "_").replace("^", ""))
        return {
            f"bias_{u}": self.bias,
            f"rmse_{u}": self.rmse,
            "nrmse_pct": self.nrmse_pct,
            "r2": self.r2,
            "n_samples": self.n,
        }


@dataclass
class Series:
    """Samples of one channel (t [s], value SI), NaN where not valid."""

    t: np.ndarray
    v: np.ndarray


@dataclass
class Waveform:
    """Measured and model series of one step in its measure window."""

    index: int
    source: str  # "live twin" or "offline re-simulation"
    phase_aligned: bool
    note: str
    window: Window
    measured: dict[str, Series] = field(default_factory=dict)
    model: dict[str, Series] = field(default_factory=dict)
    #: its overlay figure (base64 PNG) once drawn (report_figures.draw_waveforms: while the
    #: model runs); None: drawn with the page
    png: str | None = None


@dataclass
class StepReport:
    point: StepPoint
    window: Window
    flows_lpm: dict[str, float] = field(default_factory=dict)  # variant -> model flow
    steady: dict[str, bool] = field(default_factory=dict)
    residuals: dict[str, Stats] = field(default_factory=dict)

    def error_pct(self, variant: str) -> float:
        return flow_error_pct(
            self.point.measured.get("flow_lpm", math.nan), self.flows_lpm.get(variant, math.nan)
        )


@dataclass
class Provenance:
    path: str
    name: str
    protocol: str
    description: str
    status: str
    reason: str
    started_utc: str
    ended_utc: str
    duration_s: float | None
    n_steps: int
    steps_completed: int
    package_version: str
    git_commit: str
    host: str
    rig: str
    simulated: bool | None
    fast: bool | None
    clock: str | None  # wall, paced or fast (sessions before it: None, `fast` says virtual)
    files: dict[str, dict[str, Any]]  # /meta file -> sha256, bytes, verified
    stopped_at: dict[str, Any] | None  # an unfinished session: where and why
    events: list[dict[str, Any]]
    #: what judged the twin's verdict (residuals.verdict.criterion): band or en; None: a
    #: session before the choice (the band)
    model_criterion: str | None = None


@dataclass
class SessionReport:
    provenance: Provenance
    axis: str
    steps: list[StepReport]
    overall: dict[str, Stats]
    residual_source: str
    waveforms: list[Waveform]
    notes: list[str] = field(default_factory=list)


@dataclass
class Report:
    sessions: list[SessionReport]
    variants: list[str]
    params_file: str | None
    params_sha256: str | None
    generated_utc: str
    package_version: str
    git_commit: str
    executor: str = ""
    model_runs: int = 0
    model_wall_s: float = math.nan
    model_runs_cached: int = 0  # of model_runs, taken from the model-run cache (report_cache)


def flow_error_pct(measured_lpm: float, model_lpm: float) -> float:
    if (
        not (math.isfinite(measured_lpm) and math.isfinite(model_lpm))
        or abs(model_lpm) < ERROR_MIN_LPM
    ):
        return math.nan
    return 100.0 * (measured_lpm - model_lpm) / abs(model_lpm)


def num(d: dict[str, Any], k: str) -> float:
    """d[k] as a float (NaN where missing or None)."""
    v = d.get(k, math.nan)
    return float(v) if v is not None else math.nan
