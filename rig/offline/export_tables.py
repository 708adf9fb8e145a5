"""The CSV and parquet writers (pandas, pyarrow): the groups merged into one table per kind and
time base (`tables`), one file per table beside the named one; each column's unit and source in
the CSV's comment header or the parquet schema's field metadata.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rig.offline.export_data import (
    KIND_LABEL,
    ChannelData,
    ExportData,
    rate_text,
    result_units,
    step_comment,
)


@dataclass(frozen=True)
class Table:
    """One table per kind and time base (rate): step, time and each channel."""

    name: str
    kind: str
    time_s: np.ndarray
    step: np.ndarray
    channels: tuple[ChannelData, ...]
    acquisitions: tuple[str, ...] = field(default_factory=tuple)


def tables(data: ExportData) -> list[Table]:
    """The groups merged per kind where their stamps are the same (the CAN sensors and the
    analog-input node share the SYNC): one table per rate."""
    out: list[Table] = []
    for g in data.groups:
        for k, t in enumerate(out):
            if (
                t.kind == g.kind
                and t.time_s.shape == g.time_s.shape
                and np.array_equal(t.time_s, g.time_s)
                and np.array_equal(t.step, g.step)
            ):
                out[k] = Table(
                    t.name,
                    t.kind,
                    t.time_s,
                    t.step,
                    t.channels + g.channels,
                    t.acquisitions + (g.acquisition,),
                )
                break
        else:
            out.append(Table(g.name, g.kind, g.time_s, g.step, g.channels, (g.acquisition,)))
    return out


def csv_column(name: str, units: str) -> str:
    return f"{name} [{units}]" if units else name


def table_frame(t: Table):
    import pandas as pd

    cols: dict[str, np.ndarray] = {"step": t.step, csv_column("time", "s"): t.time_s}
    for c in t.channels:
        cols[csv_column(c.name, c.units)] = c.value
        if not c.valid.all():
            cols[f"{c.name} valid"] = c.valid.astype(np.uint8)
    return pd.DataFrame(cols)


def table_path(out: Path, t: Table) -> Path:
    return out.with_name(f"{out.stem}_{t.name}{out.suffix}")


def _header_lines(data: ExportData, t: Table) -> list[str]:
    lines = [
        f"# meha-rig session {data.path.name}: {KIND_LABEL.get(t.kind, t.kind)} samples, "
        f"{rate_text(t.time_s)} ({', '.join(t.acquisitions)})"
    ]
    if data.crashed:
        lines.append(f"# CRASHED session: {data.reason}")
    for c in t.channels:
        lines.append(f"# {c.name} [{c.units}]: {c.source.describe()}")
    return lines + _provenance_lines(data)


def _provenance_lines(data: ExportData) -> list[str]:
    return [f"# {k}: {str(v).replace(chr(10), ' ')}" for k, v in data.provenance.items()]


def results_frame(data: ExportData):
    """One row per step: its set-points, each result X beside its expanded uncertainty X_U
    (k = 2), E_n with a twin; None where the session has no results."""
    import pandas as pd

    units = result_units()
    names = [k for k in units if any(k in b.results for b in data.steps)]
    if not names:
        return None
    rows = []
    for b in data.steps:
        row: dict[str, object] = {"step": b.index, "status": b.status, **b.setpoints}
        row.update({csv_column(k, units[k]): b.results.get(k, np.nan) for k in names})
        rows.append(row)
    return pd.DataFrame(rows)


def _write_results_csv(data: ExportData, out: Path) -> list[Path]:
    df = results_frame(data)
    if df is None:
        return []
    p = out.with_name(f"{out.stem}_results{out.suffix}")
    with p.open("w", encoding="utf-8", newline="") as fh:
        fh.write(
            f"# meha-rig session {data.path.name}: each step's results, X_U the expanded "
            "uncertainty of X (k = 2, X's unit; docs/uncertainty.md)\n"
        )
        if data.crashed:
            fh.write(f"# CRASHED session: {data.reason}\n")
        fh.write("".join(f"{ln}\n" for ln in _provenance_lines(data)))  # as every table's
        df.to_csv(fh, index=False)
    return [p]


def write_csv(data: ExportData, out: Path) -> list[Path]:
    paths = []
    for t in tables(data):
        p = table_path(out, t)
        df = table_frame(t)
        with p.open("w", encoding="utf-8", newline="") as fh:
            fh.write("\n".join(_header_lines(data, t)) + "\n")
            # float_format None: pandas writes repr(), the shortest text that reads back to the
            # same float64
            df.to_csv(fh, index=False)
        paths.append(p)
    return paths + _write_results_csv(data, out)


def write_parquet(data: ExportData, out: Path) -> list[Path]:
    import pyarrow as pa
    import pyarrow.parquet as pq

    paths = []
    for t in tables(data):
        p = table_path(out, t)
        df = table_frame(t)
        tab = pa.Table.from_pandas(df, preserve_index=False)
        units = {"step": "", csv_column("time", "s"): "s"}
        desc = {csv_column("time", "s"): "rig clock"}
        for c in t.channels:
            units[csv_column(c.name, c.units)] = c.units
            desc[csv_column(c.name, c.units)] = c.source.describe()
        fields = [
            f.with_metadata(
                {
                    b"unit": units.get(f.name, "").encode(),
                    b"description": desc.get(f.name, "").encode(),
                }
            )
            for f in tab.schema
        ]
        meta = dict(tab.schema.metadata or {})
        meta[b"meha_rig"] = json.dumps(
            {
                "session": data.path.name,
                "kind": KIND_LABEL.get(t.kind, t.kind),
                "acquisitions": list(t.acquisitions),
                "status": data.status,
                "crashed": data.crashed,
                "reason": data.reason,
                "provenance": data.provenance,
                "steps": [json.loads(step_comment(b)) for b in data.steps],
            }
        ).encode()
        tab = tab.cast(pa.schema(fields, metadata=meta))
        pq.write_table(tab, p)
        paths.append(p)
    res = results_frame(data)
    if res is not None:
        p = out.with_name(f"{out.stem}_results{out.suffix}")
        pq.write_table(pa.Table.from_pandas(res, preserve_index=False), p)
        paths.append(p)
    return paths
