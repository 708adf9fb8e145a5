"""The ASAM MDF4 writer (asammdf): one channel group per `Group`, each channel with its source
and invalidation bits, a range event per step on the rig clock, and the session's stored files
and the provenance attached.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Literal

from rig.offline.export_data import KIND_LABEL, ExportData, Group, step_comment, step_span

if TYPE_CHECKING:
    from asammdf import MDF


def mdf_channel_name(kind: str, name: str) -> str:
    """Measured channels keep their names; the model's and the residuals' get a suffix (names
    unique in the file, valid MATLAB identifiers)."""
    return name if kind == "channels" else f"{name}_{kind}"


def _xml(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def _bus_type(bus: str) -> int:
    """The source's bus as an MDF4 bus type."""
    from asammdf.blocks.source_utils import Source

    bus_types = {"CAN (CANopen)": Source.BUS_TYPE_CAN, "RS-485 (Modbus RTU)": Source.BUS_TYPE_OTHER}
    return bus_types.get(bus, Source.BUS_TYPE_NONE)


def _header(mdf: MDF, data: ExportData) -> None:
    if data.started is not None:
        mdf.header.start_time = data.started
    mdf.header.author = str(data.provenance.get("operator", "") or "")
    mdf.header.project = "meha-rig"
    mdf.header.subject = str(data.provenance.get("protocol", ""))
    props = "".join(f'<e name="{_xml(k)}">{_xml(str(v))}</e>' for k, v in data.provenance.items())
    title = (
        f"meha-rig session {data.path.name}: protocol {data.provenance.get('protocol', '')}, "
        f"status {data.status}" + (" (CRASHED: " + _xml(data.reason) + ")" if data.crashed else "")
    )
    mdf.header.comment = (
        f"<HDcomment><TX>{_xml(title)}</TX><common_properties>{props}"
        f"</common_properties></HDcomment>"
    )


def _append_group(mdf: MDF, g: Group) -> None:
    """One channel group: the group's channels on its time base, with their sources."""
    from asammdf import Signal
    from asammdf.blocks.source_utils import Source

    sigs = []
    for c in g.channels:
        s = c.source
        src = Source(
            name=s.instrument,
            path=s.address or s.acquisition,
            comment=s.describe(),
            source_type=Source.SOURCE_TOOL if s.bus == "model" else Source.SOURCE_IO,
            bus_type=_bus_type(s.bus),
        )
        comment = (
            f"{KIND_LABEL.get(g.kind, g.kind)} {c.name} [{c.units}] from {s.describe()}"
            f"; invalidation bit set where the sample is flagged invalid"
        )
        sigs.append(
            Signal(
                samples=c.value,
                timestamps=g.time_s,
                unit=c.units,
                name=mdf_channel_name(g.kind, c.name),
                comment=comment,
                source=src,
                invalidation_bits=~c.valid,
            )
        )
    first = g.channels[0].source
    acq_src = Source(
        name=g.acquisition,
        path=first.bus or g.acquisition,
        comment=g.comment,
        source_type=Source.SOURCE_TOOL if first.bus == "model" else Source.SOURCE_BUS,
        bus_type=_bus_type(first.bus),
    )
    mdf.append(sigs, acq_name=g.name, acq_source=acq_src, comment=g.comment, common_timebase=True)


def _step_events(mdf: MDF, data: ExportData) -> None:
    """Step boundaries: a range (begin, end) event per step on the rig clock."""
    from asammdf.blocks import v4_constants as v4c
    from asammdf.blocks.v4_blocks import EventBlock

    for b in data.steps:
        lo, hi = step_span(b, data.groups)
        if not math.isfinite(lo):
            continue
        begin = EventBlock(
            event_type=v4c.EVENT_TYPE_MARKER,
            range_type=v4c.EVENT_RANGE_TYPE_BEGINNING,
            sync_type=v4c.EVENT_SYNC_TYPE_S,
            cause=v4c.EVENT_CAUSE_TOOL,
            sync_base=int(round(lo * 1e9)),
            sync_factor=1e-9,
        )
        begin.name = f"step {b.index}"
        begin.comment = step_comment(b)
        mdf.events.append(begin)
        if math.isfinite(hi):
            end = EventBlock(
                event_type=v4c.EVENT_TYPE_MARKER,
                range_type=v4c.EVENT_RANGE_TYPE_END,
                sync_type=v4c.EVENT_SYNC_TYPE_S,
                cause=v4c.EVENT_CAUSE_TOOL,
                sync_base=int(round(hi * 1e9)),
                sync_factor=1e-9,
            )
            end.name = f"step {b.index}"
            end.comment = step_comment(b)
            end.range_start = len(mdf.events) - 1  # type: ignore[assignment]  # asammdf: int | None
            mdf.events.append(end)


def _attachments(mdf: MDF, data: ExportData) -> None:
    """The protocol, rig file, parameters and provenance, embedded."""
    for name, text in data.files.items():
        mdf.attach(
            text.encode("utf-8"),
            file_name=name,
            comment=f"session /meta/{name}",
            mime="text/yaml" if name.endswith((".yaml", ".yml")) else "text/plain",
        )
    mdf.attach(
        json.dumps(data.provenance, indent=1).encode("utf-8"),
        file_name="provenance.json",
        comment="provenance of the session and of this export",
        mime="application/json",
    )
    mdf.attach(
        json.dumps([json.loads(step_comment(b)) for b in data.steps], indent=1).encode("utf-8"),
        file_name="steps.json",
        comment="the exported steps",
        mime="application/json",
    )


def write_mdf4(data: ExportData, out: Path, compression: Literal[0, 1, 2] = 2) -> Path:
    """compression: asammdf's 0 none, 1 deflate, 2 transposed deflate (the default here: the
    smallest file for slowly varying float64 signals)."""
    from asammdf import MDF

    mdf = MDF(version="4.10")
    _header(mdf, data)
    for g in data.groups:
        _append_group(mdf, g)
    _step_events(mdf, data)
    _attachments(mdf, data)
    saved = mdf.save(out, overwrite=True, compression=compression)
    mdf.close()
    return Path(saved)
