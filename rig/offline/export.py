"""Session export for the tools test engineers use: ASAM MDF4 (asammdf), NI TDMS (npTDMS), CSV and
parquet (pandas / pyarrow). `rig export` is the command (rig/cli/export.py); docs/export.md says
what each file holds.

The session is read through `rig.session` only (`open`, `steps`, `channel`, `summary`, `meta`,
`files`), so a file of any layout the reader knows exports, a crashed one included. Samples are
written as recorded (float64, the rig clock's seconds), so every tool reads back the same bits.

    data = collect(rig.session.open(path), steps=None, kinds=("channels", "model", "residual"))
    write(data, "mdf4", Path("x.mf4"))

Channels are grouped by *acquisition*: what sampled them at one rate on one time base:

- `can_sync`: the CANopen sensors' TPDOs on the rig's 1 kHz SYNC (pressure transmitters, the
  position sensor);
- `analog_input`: the CiA 401 analog-input node that samples the amplifier's monitor outputs on
  the same SYNC (coil current and voltage);
- `flowmeter`: the flow meter's Modbus polls (~15 Hz);
- `twin`: the live model's predictions and residuals, at the measurement stamps.

Within one kind (measured, model, residual) channels of an acquisition that share a time base
exactly make one group (an MDF4 channel group, a CSV/parquet table); one that does not (the
model's x_L carries its own stamps) gets a group of its own.

Here: the entry point (`export_session`, `write`). The parts, their names importable from here:
`export_data` (what an export holds), `export_collect` (reading the session), `export_mdf4`,
`export_tdms`, `export_tables` (CSV and parquet).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

from rig.offline.export_collect import channel_sources, collect, parse_kinds, parse_steps
from rig.offline.export_data import (
    KIND_LABEL,
    KIND_NAMES,
    UNIFORM_RTOL,
    ChannelData,
    ChannelSource,
    ExportData,
    ExportError,
    Group,
    StepBound,
    rate_text,
    step_comment,
    step_span,
    uniform_increment,
)
from rig.offline.export_mdf4 import mdf_channel_name, write_mdf4
from rig.offline.export_tables import (
    Table,
    csv_column,
    table_frame,
    table_path,
    tables,
    write_csv,
    write_parquet,
)
from rig.offline.export_tdms import tdms_group_name, write_tdms

if TYPE_CHECKING:
    from rig.session import SessionSource

__all__ = [
    "FORMATS",
    "SUFFIX",
    "KIND_NAMES",
    "KIND_LABEL",
    "UNIFORM_RTOL",
    "ExportError",
    "ChannelSource",
    "ChannelData",
    "StepBound",
    "Group",
    "ExportData",
    "rate_text",
    "uniform_increment",
    "step_comment",
    "step_span",
    "channel_sources",
    "parse_steps",
    "parse_kinds",
    "collect",
    "mdf_channel_name",
    "write_mdf4",
    "tdms_group_name",
    "write_tdms",
    "Table",
    "tables",
    "csv_column",
    "table_frame",
    "table_path",
    "write_csv",
    "write_parquet",
    "default_out",
    "write",
    "export_session",
]

FORMATS = ("mdf4", "tdms", "csv", "parquet")
SUFFIX = {"mdf4": ".mf4", "tdms": ".tdms", "csv": ".csv", "parquet": ".parquet"}


def default_out(session_path: Path, fmt: str) -> Path:
    return session_path.with_suffix(SUFFIX[fmt])


def write(data: ExportData, fmt: str, out: Path) -> list[Path]:
    """Write the export; returns the files written."""
    if fmt not in FORMATS:
        raise ExportError(f"--format {fmt!r}: allowed {', '.join(FORMATS)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    from rig.session.outfiles import replacing

    # written in a private folder, then renamed over the names: never through a planted symlink
    with replacing(out.parent) as tmp_dir:
        tmp = tmp_dir / out.name
        if fmt == "mdf4":
            written = [write_mdf4(data, tmp)]
        elif fmt == "tdms":
            written = [write_tdms(data, tmp)]
        elif fmt == "csv":
            written = write_csv(data, tmp)
        else:
            written = write_parquet(data, tmp)
    return [out.parent / p.name for p in written]


def export_session(
    path: "str | os.PathLike[str] | SessionSource",
    fmt: str,
    out: str | os.PathLike | None = None,
    steps: Sequence[int] | None = None,
    kinds: Sequence[str] = ("channels", "model", "residual"),
) -> tuple[ExportData, list[Path]]:
    from rig import session as S

    if isinstance(path, S.SessionSource):  # a catalog's session: --out default here, by name
        p = Path(Path(path.path).name)
        sess = path.open_session()
    else:
        p = Path(path)
        sess = S.open_or_raise(p, ExportError)
    with sess:
        data = collect(sess, steps, kinds)
    if not data.groups:
        raise ExportError(
            f"{p}: nothing to export (no samples of {', '.join(KIND_LABEL.get(k, k) for k in kinds)} "
            f"in the selected steps)"
        )
    return data, write(data, fmt, Path(out) if out else default_out(p, fmt))
