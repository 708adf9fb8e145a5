"""The NI TDMS writer (npTDMS): the session's provenance and files on the root, one group per
step and kind, a time channel per acquisition (waveform properties where the time base is
uniform) and each channel with a "valid" channel beside it where samples are flagged.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from nptdms import ChannelObject, GroupObject

from rig.offline.export_data import (
    KIND_LABEL,
    ExportData,
    Group,
    StepBound,
    step_span,
    uniform_increment,
)


def tdms_group_name(step: int, kind: str) -> str:
    return f"step {step:03d} {KIND_LABEL.get(kind, kind)}"


def _tdms_value(v: object) -> object:
    if isinstance(v, bool):
        return int(v)  # TDMS has booleans, but LabVIEW and DIAdem show them oddly
    return v


def _root_props(data: ExportData) -> dict[str, object]:
    root_props: dict[str, object] = {
        "name": data.path.stem,
        "author": str(data.provenance.get("operator", "") or ""),
        "description": (
            f"meha-rig session {data.path.name}, status {data.status}"
            + (f" (CRASHED: {data.reason})" if data.crashed else "")
        ),
    }
    root_props.update({k: _tdms_value(v) for k, v in data.provenance.items()})
    for name, text in data.files.items():
        root_props[f"file_{name}"] = text
    return root_props


def _waveform_props(t: np.ndarray, start: _dt.datetime | None) -> dict[str, object]:
    """The waveform properties of a channel on a uniform time base t (none otherwise)."""
    inc = uniform_increment(t)
    if inc is None or not t.size:
        return {}
    props: dict[str, object] = {
        "wf_increment": inc,
        "wf_start_offset": float(t[0]),
        "wf_samples": int(t.size),
        "wf_xunit_string": "s",
    }
    if start is not None:
        props["wf_start_time"] = np.datetime64(
            (start + _dt.timedelta(seconds=float(t[0])))
            .astimezone(_dt.timezone.utc)
            .replace(tzinfo=None),
            "us",
        )
    return props


def _group_channels(
    gname: str, g: Group, kind: str, a: int, e: int, start: _dt.datetime | None
) -> list[ChannelObject]:
    """One acquisition's samples a:e in the TDMS group `gname`: its time channel, then each
    channel (and its "valid" channel where some samples are flagged)."""
    from nptdms import ChannelObject

    t = g.time_s[a:e]
    tname = f"time {g.acquisition}" + (
        ""
        if g.name == f"{KIND_LABEL.get(kind, kind)}_{g.acquisition}"
        else f" ({', '.join(c.name for c in g.channels)})"
    )
    chans = [
        ChannelObject(
            gname,
            tname,
            t,
            properties={"unit_string": "s", "description": f"rig clock, {g.comment}"},
        )
    ]
    wf = _waveform_props(t, start)
    for c in g.channels:
        props: dict[str, object] = {
            "unit_string": c.units,
            "description": f"{c.name} from {c.source.describe()}",
            "source": c.source.describe(),
            "acquisition": g.acquisition,
            "time_channel": tname,
            "NI_ChannelName": c.name,
        }
        props.update(wf)
        ok = c.valid[a:e]
        if not ok.all():
            props["valid_channel"] = f"{c.name} valid"
        chans.append(ChannelObject(gname, c.name, c.value[a:e], properties=props))
        if not ok.all():
            chans.append(
                ChannelObject(
                    gname,
                    f"{c.name} valid",
                    ok.astype(np.uint8),
                    properties={"description": f"1 = a real reading of {c.name}, 0 = flagged"},
                )
            )
    return chans


def _step_objects(data: ExportData, b: StepBound, kind: str) -> list[GroupObject | ChannelObject]:
    """The TDMS group of one step and kind, and its channels ([] if it has no samples)."""
    from nptdms import GroupObject

    lo, hi = step_span(b, data.groups)
    gprops: dict[str, object] = {
        "step": b.index,
        "kind": KIND_LABEL.get(kind, kind),
        "status": b.status,
        "label": b.label,
        "t_start_s": lo,
        "t_end_s": hi,
        "measure_start_s": b.measure_start_s,
        "measure_end_s": b.measure_end_s,
    }
    gprops.update(b.setpoints)
    if b.suspended:  # TDMS properties are scalars: the suspensions as JSON [[t0_s, t1_s], ...]
        gprops["suspended_s"] = json.dumps(
            [[a, e if math.isfinite(e) else None] for a, e in b.suspended]
        )
    gname = tdms_group_name(b.index, kind)
    chans: list[ChannelObject] = []
    for g in (g for g in data.groups if g.kind == kind):
        sl = [(a, e) for (s, a, e) in g.step_slices() if s == b.index]
        if sl:
            chans += _group_channels(gname, g, kind, *sl[0], data.started)
    return [GroupObject(gname, properties=gprops)] + chans if chans else []


def write_tdms(data: ExportData, out: Path) -> Path:
    from nptdms import RootObject, TdmsWriter

    with TdmsWriter(str(out)) as w:
        objs: list = [RootObject(_root_props(data))]
        for b in data.steps:
            for kind in dict.fromkeys(g.kind for g in data.groups):
                objs.extend(_step_objects(data, b, kind))
        w.write_segment(objs)
    return out
