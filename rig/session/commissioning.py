"""/commissioning: what the rig's checks before the first step found (rig/run/commissioning.py),
pre-created empty (nothing can be created under SWMR) and appended once the checks ran:

    /commissioning/checks   (n,) compound: one row per check (pass | fail | off) with what was
                            compared, the tolerance and the one-line finding
    /commissioning/probe    (0 or 1,) compound: the probe's drive and windows (rig time)
    /commissioning/samples  (n,) compound: the rest and the probe's samples, measured and the
                            model's, one row a sample (phase, source, channel, t_s, value)

Layout documented in docs/sessions.md; fixed-length strings and plain numbers only (h5dump reads
it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import h5py
import numpy as np

__all__ = ["CHECK_DT", "PROBE_DT", "SAMPLE_DT", "CommissioningRecord", "create_commissioning"]

CHECK_DT = np.dtype(
    [
        ("check", "S16"),
        ("instrument", "S48"),
        ("result", "S8"),  # pass | fail | off
        ("effect", "S8"),  # refuse | warn | off (the rig file's checks.<name>.commissioning)
        ("channel", "S8"),
        ("measured", "f8"),
        ("expected", "f8"),
        ("tolerance", "f8"),
        ("units", "S8"),
        ("detail", "S400"),
    ]
)
PROBE_DT = np.dtype(
    [
        ("frequency_hz", "f8"),
        ("vpp_v", "f8"),
        ("offset_v", "f8"),
        ("gain", "f8"),
        ("load_kg", "f8"),  # the load the model was run with (from p_h's rest reading)
        ("accumulator_pa", "f8"),  # the low side's rest reading
        ("rest_start_s", "f8"),
        ("drive_on_s", "f8"),
        ("window_start_s", "f8"),
        ("window_end_s", "f8"),
    ]
)
SAMPLE_DT = np.dtype(
    [("phase", "S8"), ("source", "S8"), ("channel", "S8"), ("t_s", "f8"), ("value", "f8")]
)


@dataclass
class CommissioningRecord:
    checks: h5py.Dataset
    probe: h5py.Dataset
    samples: h5py.Dataset

    def append(
        self,
        checks: Sequence[Mapping[str, Any]],
        probe: Mapping[str, float] | None,
        samples: Mapping[tuple[str, str, str], tuple[np.ndarray, np.ndarray]],
    ) -> None:
        """checks: rows by CHECK_DT's names; probe: PROBE_DT's; samples: (phase, source,
        channel) -> (t, value)."""
        rows = np.zeros(len(checks), CHECK_DT)
        for k, c in enumerate(checks):
            for name in CHECK_DT.names or ():
                v = c.get(name, "" if CHECK_DT[name].kind == "S" else np.nan)
                rows[k][name] = (
                    str(v).encode()[: CHECK_DT[name].itemsize] if CHECK_DT[name].kind == "S" else v
                )
        _grow(self.checks, rows)
        if probe is not None:
            p = np.zeros(1, PROBE_DT)
            for name in PROBE_DT.names or ():
                p[0][name] = float(probe.get(name, np.nan))
            _grow(self.probe, p)
        parts = []
        for (phase, source, ch), (t, v) in samples.items():
            r = np.zeros(len(t), SAMPLE_DT)
            r["phase"], r["source"], r["channel"] = phase.encode(), source.encode(), ch.encode()
            # the model's values to float32, as in the steps' twin tables (its own tolerance,
            # >= 1e-6 relative, is far above float32's 6e-8): its float64 noise was 8 bytes a
            # sample, half a smoke session's file (layout 4); measured values stay as given
            r["t_s"] = t
            r["value"] = np.asarray(v, np.float64).astype(np.float32) if source == "model" else v
            parts.append(r)
        if parts:
            _grow(self.samples, np.concatenate(parts))


def _grow(ds: h5py.Dataset, rows: np.ndarray) -> None:
    n = ds.shape[0]
    ds.resize((n + len(rows),))
    ds[n:] = rows


def create_commissioning(f: h5py.File, deflate_level: int) -> CommissioningRecord:
    g = f.create_group("commissioning")
    g.attrs["doc"] = (
        "the plausibility checks before the first step (docs/sessions.md): checks, the probe's "
        "drive and windows, the rest and probe samples (measured and model)"
    )
    filt = {"shuffle": True, "compression": "gzip", "compression_opts": int(deflate_level)}
    ch = g.create_dataset(
        "checks", shape=(0,), maxshape=(None,), chunks=(16,), dtype=CHECK_DT, **filt
    )
    ch.attrs["doc"] = "one row per check: pass | fail | off, what was compared, the finding"
    pr = g.create_dataset("probe", shape=(0,), maxshape=(1,), chunks=(1,), dtype=PROBE_DT)
    pr.attrs["doc"] = "the probe's drive (generator settings, V) and its windows (rig time, s)"
    sa = g.create_dataset(
        "samples", shape=(0,), maxshape=(None,), chunks=(4096,), dtype=SAMPLE_DT, **filt
    )
    sa.attrs["doc"] = (
        "rest and probe samples: phase rest|probe, source measured|model, channel, t_s "
        "(rig time), value (SI: the channel's units in /steps/*/channels)"
    )
    return CommissioningRecord(ch, pr, sa)
