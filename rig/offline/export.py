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
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Literal, Mapping, Sequence

import numpy as np

if TYPE_CHECKING:
    from rig.session import Session

FORMATS = ("mdf4", "tdms", "csv", "parquet")
SUFFIX = {"mdf4": ".mf4", "tdms": ".tdms", "csv": ".csv", "parquet": ".parquet"}
#: kind names on the command line -> the session's kinds
KIND_NAMES = {"measured": "channels", "model": "model", "residual": "residual"}
KIND_LABEL = {v: k for k, v in KIND_NAMES.items()}
#: relative spread of the sample intervals below which a time base counts as uniform (TDMS
#: wf_increment): the --fast clock's stamps are multiples of 1 ms up to float rounding (~1e-13
#: relative); a real bench's receive stamps jitter by ~1e-2 and get an explicit time channel
UNIFORM_RTOL = 1e-9


class ExportError(ValueError):
    """The export cannot be made as asked; the message names the file, the option and what is
    allowed."""


# -- what is exported -------------------------------------------------------------------------------

@dataclass(frozen=True)
class ChannelSource:
    """Where a channel's samples came from."""
    acquisition: str               # can_sync | analog_input | flowmeter | twin | other
    instrument: str                # e.g. "pressure transmitter", "Promass 83 flow meter"
    bus: str                       # "CAN (CANopen)", "RS-485 (Modbus RTU)", "model", ""
    address: str                   # "node 0x12", "node 0x30 input 1", "register 2008 (PDU)", ""

    def describe(self) -> str:
        parts = [self.instrument] + [p for p in (self.address, self.bus) if p]
        return ", ".join(parts)


@dataclass(frozen=True)
class ChannelData:
    name: str
    units: str
    source: ChannelSource
    value: np.ndarray              # float64, as recorded (NaN where the writer had no reading)
    valid: np.ndarray              # bool


@dataclass(frozen=True)
class StepBound:
    """A step's boundaries on the rig clock and its setpoints."""
    index: int
    status: str
    t_start_s: float
    t_end_s: float
    measure_start_s: float
    measure_end_s: float
    setpoints: dict[str, float]
    label: str = ""


@dataclass(frozen=True)
class Group:
    """Channels of one kind sampled on one time base, the selected steps one after another."""
    kind: str                      # channels | model | residual
    acquisition: str
    name: str                      # unique in the export: measured_can_sync, model_twin, ...
    time_s: np.ndarray
    step: np.ndarray               # the step of each sample (int32)
    channels: tuple[ChannelData, ...]

    @property
    def comment(self) -> str:
        srcs = sorted({c.source.describe() for c in self.channels})
        return (f"{KIND_LABEL.get(self.kind, self.kind)} samples, acquisition {self.acquisition}"
                f" ({rate_text(self.time_s)}): " + "; ".join(srcs))

    def step_slices(self) -> list[tuple[int, int, int]]:
        """(step, first sample, end sample) of each step's run of samples."""
        if self.step.size == 0:
            return []
        cut = np.flatnonzero(np.diff(self.step)) + 1
        starts = np.concatenate([[0], cut])
        ends = np.concatenate([cut, [self.step.size]])
        return [(int(self.step[a]), int(a), int(b)) for a, b in zip(starts, ends)]


@dataclass(frozen=True)
class ExportData:
    path: Path
    status: str                    # completed / aborted / failed / crashed / running
    crashed: bool
    reason: str
    started: _dt.datetime | None
    provenance: dict[str, str | int | float | bool]
    files: dict[str, str]          # protocol.yaml, rig.yaml, parameters.yaml, ... verbatim
    steps: tuple[StepBound, ...]
    groups: tuple[Group, ...]


def rate_text(t: np.ndarray) -> str:
    if t.size < 2:
        return "1 sample" if t.size == 1 else "no samples"
    d = np.diff(t)
    d = d[d > 0]
    if not d.size:
        return f"{t.size} samples"
    return f"{1.0 / float(np.median(d)):.4g} Hz"


def uniform_increment(t: np.ndarray) -> float | None:
    """The sample interval if t is uniform to UNIFORM_RTOL, else None."""
    if t.size < 2:
        return None
    d = np.diff(t)
    dt = float(np.median(d))
    if dt <= 0 or np.max(np.abs(d - dt)) > UNIFORM_RTOL * dt:
        return None
    return (float(t[-1]) - float(t[0])) / (t.size - 1)


# -- sources, from the rig file stored in the session ----------------------------------------------

def channel_sources(rig_text: str | None) -> dict[str, ChannelSource]:
    """Measured channel -> its instrument, bus and address, from the session's stored rig file
    (the built-in simulated rig's when the session has none)."""
    import yaml

    from drivers.rigfile import RigConfig, builtin_path
    text = rig_text if rig_text else builtin_path().read_text()
    try:
        cfg = RigConfig.model_validate(yaml.safe_load(text))
    except Exception:  # noqa: BLE001 - an old or foreign rig file: the sources stay unnamed
        return {}
    can = "CAN (CANopen)"
    out: dict[str, ChannelSource] = {
        str(ch): ChannelSource("can_sync", "pressure transmitter", can, f"node 0x{nid:02X}")
        for ch, nid in cfg.pressure.nodes.items()}
    pos = f"node 0x{cfg.position.node_id:02X}"
    out["x_L"] = ChannelSource("can_sync", "position sensor (position)", can, pos)
    out["v_L"] = ChannelSource("can_sync", "position sensor (velocity)", can, pos)
    cm = cfg.current_monitor
    if cm is not None:
        nid = f"node 0x{cm.node_id:02X}"
        out["i_coil"] = ChannelSource("analog_input", "analog-input module, amplifier current "
                                      "monitor", can, f"{nid} input {cm.inputs[0]}")
        out["u_coil"] = ChannelSource("analog_input", "analog-input module, amplifier voltage "
                                      "monitor", can, f"{nid} input {cm.inputs[1]}")
    fm = cfg.flowmeter
    if fm is not None:
        rm = fm.register_map()
        bus = "RS-485 (Modbus RTU)"
        dev = f"device {fm.device_id}"
        out["flow"] = ChannelSource("flowmeter", f"flow meter {fm.preset} (volume flow)", bus,
                                    f"{dev} register {rm.volume_flow.address} (PDU)")
        out["volume"] = ChannelSource("flowmeter", f"flow meter {fm.preset} (totaliser)", bus,
                                      f"{dev} register {rm.totalizer.address} (PDU)")
    return out


def _source_for(kind: str, name: str, sources: Mapping[str, ChannelSource]) -> ChannelSource:
    if kind == "model":
        return ChannelSource("twin", f"live model (twin) prediction of {name}", "model", "")
    if kind == "residual":
        return ChannelSource("twin", f"residual: measured {name} minus the live model's", "model", "")
    return sources.get(name, ChannelSource("other", name, "", ""))


# -- reading the session ----------------------------------------------------------------------------

def parse_steps(text: str | None) -> tuple[int, ...] | None:
    """'0,2,5-7' -> (0, 2, 5, 6, 7); None: every step."""
    if text is None or not text.strip():
        return None
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
        if not m:
            raise ExportError(f"--steps {text!r}: '{part}' is not a step index or a range "
                              f"(allowed: indices >= 0 and ranges, e.g. 0,2,5-7)")
        a = int(m.group(1))
        b = int(m.group(2)) if m.group(2) else a
        if b < a:
            raise ExportError(f"--steps {text!r}: range '{part}' runs backwards")
        out.extend(range(a, b + 1))
    return tuple(dict.fromkeys(out))


def parse_kinds(text: str | None) -> tuple[str, ...]:
    """'measured,model' -> ('channels', 'model')."""
    if text is None or not text.strip():
        return tuple(KIND_NAMES.values())
    out = []
    for k in (x.strip() for x in text.split(",") if x.strip()):
        if k not in KIND_NAMES:
            raise ExportError(f"--kinds {text!r}: '{k}' is not a kind (allowed: "
                              f"{', '.join(KIND_NAMES)})")
        out.append(KIND_NAMES[k])
    return tuple(dict.fromkeys(out))


def _num(v: object) -> float:
    try:
        return float(v)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _provenance(session: "Session", data_path: Path) -> dict[str, str | int | float | bool]:
    from rig import __version__
    meta = session.meta
    prov: dict[str, str | int | float | bool] = {}
    for k in ("protocol", "started", "ended", "operator", "layout_version", "package_version",
              "git_commit", "host", "python", "h5py_version", "hdf5_version", "rig_name",
              "rig_simulated", "fast", "n_steps", "steps_done", "samples", "flow_area_m2",
              "settle_includes_ramp"):
        v = meta.get(k)
        if isinstance(v, (bool, int, float, str)) and not isinstance(v, type(None)):
            prov[k] = v
    prov["status"] = str(session.status)
    prov["crashed"] = bool(session.crashed)
    prov["reason"] = str(session.reason or "")
    if session.crashed:
        prov["note"] = ("this session CRASHED: its writer stopped without closing it (killed or "
                        "power lost); it holds every completed step and the samples up to the "
                        "last flush; a step without a summary row is 'incomplete'")
    for name, h in sorted((meta.get("sha256") or {}).items()):
        prov[f"sha256_{name}"] = str(h)
    for k in ("identities", "limits_in_force"):
        if isinstance(meta.get(k), str):
            prov[k] = meta[k]
    prov["session_file"] = data_path.name
    prov["session_sha256"] = _sha256(data_path)
    prov["exported_by"] = f"meha-rig {__version__} rig export"
    prov["exported_at"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    return prov


def _step_bounds(session: "Session", wanted: Sequence[int]) -> list[StepBound]:
    summ = session.summary
    rows = {int(i): r for i, r in summ.iterrows()} if len(summ) else {}
    infos = {s.index: s for s in session.steps}
    out = []
    for i in wanted:
        info = infos[i]
        r = rows.get(i)
        get = (lambda k: _num(r[k]) if r is not None and k in r.index else math.nan)  # noqa: E731
        out.append(StepBound(index=i, status=info.status, t_start_s=get("t_start_s"),
                             t_end_s=get("t_end_s"), measure_start_s=get("measure_start_s"),
                             measure_end_s=get("measure_end_s"),
                             setpoints=dict(info.setpoints),
                             label=str(info.attrs.get("label", "") or "")))
    return out


@dataclass
class _Bucket:
    time_s: np.ndarray
    step: np.ndarray
    channels: list[ChannelData] = field(default_factory=list)


def collect(session: "Session", steps: Sequence[int] | None = None,
            kinds: Sequence[str] = ("channels", "model", "residual")) -> ExportData:
    """Everything the writers need, read through the session reader. Steps without data (not
    run) are left out; a crashed session's incomplete step is kept."""
    infos = {s.index: s for s in session.steps}
    if steps is None:
        wanted = [i for i, s in sorted(infos.items()) if s.status != "not run"]
    else:
        bad = [i for i in steps if i not in infos]
        if bad:
            raise ExportError(f"{session.path}: --steps: step {bad[0]} is not in this session "
                              f"(allowed: 0..{max(infos) if infos else -1})")
        wanted = [i for i in steps]
    declared = session.channels
    sources = channel_sources(session.files.get("rig.yaml"))
    groups: list[Group] = []
    for kind in kinds:
        names = list(declared.get(kind, {}))
        # acquisition -> list of (time arrays per step, channel data per step)
        buckets: dict[tuple[str, int], _Bucket] = {}
        signatures: dict[str, list[bytes]] = {}
        for name in names:
            src = _source_for(kind, name, sources)
            ts, vs, oks, st = [], [], [], []
            for i in wanted:
                try:
                    c = session.channel(i, name, kind)
                except KeyError:
                    continue
                ts.append(c.time)
                vs.append(c.value)
                oks.append(c.valid)
                st.append(np.full(c.time.size, i, np.int32))
            if not ts:
                continue
            t = np.concatenate(ts)
            if t.size == 0:
                continue
            sig = t.tobytes()
            # channels of one acquisition on exactly the same stamps share a group
            keyset = signatures.setdefault(src.acquisition, [])
            if sig in keyset:
                k = keyset.index(sig)
            else:
                keyset.append(sig)
                k = len(keyset) - 1
            b = buckets.setdefault((src.acquisition, k), _Bucket(t, np.concatenate(st)))
            b.channels.append(ChannelData(name, declared[kind][name], src,
                                       np.ascontiguousarray(np.concatenate(vs), dtype=np.float64),
                                       np.concatenate(oks).astype(bool)))
        for (acq, k), b in buckets.items():
            label = KIND_LABEL.get(kind, kind)
            gname = f"{label}_{acq}" + (f"_{'_'.join(c.name for c in b.channels)}" if k else "")
            groups.append(Group(kind, acq, gname, np.ascontiguousarray(b.time_s, dtype=np.float64),
                                b.step, tuple(b.channels)))
    return ExportData(path=Path(session.path), status=str(session.status),
                      crashed=bool(session.crashed), reason=str(session.reason or ""),
                      started=session.started, provenance=_provenance(session, Path(session.path)),
                      files=dict(session.files), steps=tuple(_step_bounds(session, wanted)),
                      groups=tuple(groups))


# -- MDF4 (asammdf) ---------------------------------------------------------------------------------

def mdf_channel_name(kind: str, name: str) -> str:
    """Measured channels keep their names; the model's and the residuals' get a suffix (names
    unique in the file, valid MATLAB identifiers)."""
    return name if kind == "channels" else f"{name}_{kind}"


def _xml(s: str) -> str:
    return (s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def _step_comment(b: StepBound) -> str:
    d = {"step": b.index, "status": b.status, "label": b.label, "t_start_s": b.t_start_s,
         "t_end_s": b.t_end_s, "measure_start_s": b.measure_start_s,
         "measure_end_s": b.measure_end_s, **b.setpoints}
    return json.dumps({k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                       for k, v in d.items()})


def step_span(b: StepBound, groups: Iterable[Group]) -> tuple[float, float]:
    """A step's start and end on the rig clock: the summary's, else (an incomplete step of a
    crashed session) its first and last sample."""
    lo, hi = b.t_start_s, b.t_end_s
    if not (math.isfinite(lo) and math.isfinite(hi)):
        ts = [g.time_s[a:e] for g in groups for (s, a, e) in g.step_slices() if s == b.index]
        ts = [t for t in ts if t.size]
        if ts:
            lo = lo if math.isfinite(lo) else float(min(t.min() for t in ts))
            hi = hi if math.isfinite(hi) else float(max(t.max() for t in ts))
    return lo, hi


def write_mdf4(data: ExportData, out: Path, compression: Literal[0, 1, 2] = 2) -> Path:
    """compression: asammdf's 0 none, 1 deflate, 2 transposed deflate (the default here: the
    smallest file for slowly varying float64 signals)."""
    from asammdf import MDF, Signal
    from asammdf.blocks import v4_constants as v4c
    from asammdf.blocks.source_utils import Source
    from asammdf.blocks.v4_blocks import EventBlock

    mdf = MDF(version="4.10")
    if data.started is not None:
        mdf.header.start_time = data.started
    mdf.header.author = str(data.provenance.get("operator", "") or "")
    mdf.header.project = "meha-rig"
    mdf.header.subject = str(data.provenance.get("protocol", ""))
    props = "".join(f'<e name="{_xml(k)}">{_xml(str(v))}</e>' for k, v in data.provenance.items())
    title = (f"meha-rig session {data.path.name}: protocol {data.provenance.get('protocol', '')}, "
             f"status {data.status}" + (" (CRASHED: " + _xml(data.reason) + ")" if data.crashed
                                        else ""))
    mdf.header.comment = (f"<HDcomment><TX>{_xml(title)}</TX><common_properties>{props}"
                          f"</common_properties></HDcomment>")
    bus_types = {"CAN (CANopen)": Source.BUS_TYPE_CAN, "RS-485 (Modbus RTU)": Source.BUS_TYPE_OTHER}
    group_index: dict[str, int] = {}
    for g in data.groups:
        sigs = []
        for c in g.channels:
            s = c.source
            src = Source(name=s.instrument, path=s.address or s.acquisition, comment=s.describe(),
                         source_type=Source.SOURCE_TOOL if s.bus == "model" else Source.SOURCE_IO,
                         bus_type=bus_types.get(s.bus, Source.BUS_TYPE_NONE))
            comment = (f"{KIND_LABEL.get(g.kind, g.kind)} {c.name} [{c.units}] from {s.describe()}"
                       f"; invalidation bit set where the sample is flagged invalid")
            sigs.append(Signal(samples=c.value, timestamps=g.time_s, unit=c.units,
                               name=mdf_channel_name(g.kind, c.name), comment=comment, source=src,
                               invalidation_bits=~c.valid))
        first = g.channels[0].source
        acq_src = Source(name=g.acquisition, path=first.bus or g.acquisition, comment=g.comment,
                         source_type=Source.SOURCE_TOOL if first.bus == "model" else Source.SOURCE_BUS,
                         bus_type=bus_types.get(first.bus, Source.BUS_TYPE_NONE))
        mdf.append(sigs, acq_name=g.name, acq_source=acq_src, comment=g.comment,
                   common_timebase=True)
        group_index[g.name] = len(mdf.groups) - 1
    # step boundaries: a range (begin, end) event per step on the rig clock
    for b in data.steps:
        lo, hi = step_span(b, data.groups)
        if not math.isfinite(lo):
            continue
        begin = EventBlock(event_type=v4c.EVENT_TYPE_MARKER, range_type=v4c.EVENT_RANGE_TYPE_BEGINNING,
                           sync_type=v4c.EVENT_SYNC_TYPE_S, cause=v4c.EVENT_CAUSE_TOOL,
                           sync_base=int(round(lo * 1e9)), sync_factor=1e-9)
        begin.name = f"step {b.index}"
        begin.comment = _step_comment(b)
        mdf.events.append(begin)
        if math.isfinite(hi):
            end = EventBlock(event_type=v4c.EVENT_TYPE_MARKER, range_type=v4c.EVENT_RANGE_TYPE_END,
                             sync_type=v4c.EVENT_SYNC_TYPE_S, cause=v4c.EVENT_CAUSE_TOOL,
                             sync_base=int(round(hi * 1e9)), sync_factor=1e-9)
            end.name = f"step {b.index}"
            end.comment = _step_comment(b)
            end.range_start = len(mdf.events) - 1      # type: ignore[assignment]  # asammdf: int | None
            mdf.events.append(end)
    # the protocol, rig file, parameters and provenance, embedded
    for name, text in data.files.items():
        mdf.attach(text.encode("utf-8"), file_name=name, comment=f"session /meta/{name}",
                   mime="text/yaml" if name.endswith((".yaml", ".yml")) else "text/plain")
    mdf.attach(json.dumps(data.provenance, indent=1).encode("utf-8"), file_name="provenance.json",
               comment="provenance of the session and of this export", mime="application/json")
    mdf.attach(json.dumps([json.loads(_step_comment(b)) for b in data.steps], indent=1)
               .encode("utf-8"), file_name="steps.json", comment="the exported steps",
               mime="application/json")
    saved = mdf.save(out, overwrite=True, compression=compression)
    mdf.close()
    return Path(saved)


# -- TDMS (npTDMS) ----------------------------------------------------------------------------------

def tdms_group_name(step: int, kind: str) -> str:
    return f"step {step:03d} {KIND_LABEL.get(kind, kind)}"


def _tdms_value(v: object) -> object:
    if isinstance(v, bool):
        return int(v)          # TDMS has booleans, but LabVIEW and DIAdem show them oddly
    return v


def write_tdms(data: ExportData, out: Path) -> Path:
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    start = data.started
    root_props: dict[str, object] = {"name": data.path.stem, "author": str(
        data.provenance.get("operator", "") or ""), "description": (
        f"meha-rig session {data.path.name}, status {data.status}"
        + (f" (CRASHED: {data.reason})" if data.crashed else ""))}
    root_props.update({k: _tdms_value(v) for k, v in data.provenance.items()})
    for name, text in data.files.items():
        root_props[f"file_{name}"] = text
    with TdmsWriter(str(out)) as w:
        objs: list = [RootObject(root_props)]
        for b in data.steps:
            lo, hi = step_span(b, data.groups)
            for kind in dict.fromkeys(g.kind for g in data.groups):
                gprops: dict[str, object] = {
                    "step": b.index, "kind": KIND_LABEL.get(kind, kind), "status": b.status,
                    "label": b.label, "t_start_s": lo, "t_end_s": hi,
                    "measure_start_s": b.measure_start_s, "measure_end_s": b.measure_end_s}
                gprops.update(b.setpoints)
                gname = tdms_group_name(b.index, kind)
                chans = []
                for g in (g for g in data.groups if g.kind == kind):
                    sl = [(a, e) for (s, a, e) in g.step_slices() if s == b.index]
                    if not sl:
                        continue
                    a, e = sl[0]
                    t = g.time_s[a:e]
                    tname = f"time {g.acquisition}" + (
                        "" if g.name == f"{KIND_LABEL.get(kind, kind)}_{g.acquisition}"
                        else f" ({', '.join(c.name for c in g.channels)})")
                    inc = uniform_increment(t)
                    chans.append(ChannelObject(gname, tname, t, properties={
                        "unit_string": "s", "description": f"rig clock, {g.comment}"}))
                    for c in g.channels:
                        props: dict[str, object] = {
                            "unit_string": c.units, "description": f"{c.name} from "
                            f"{c.source.describe()}", "source": c.source.describe(),
                            "acquisition": g.acquisition, "time_channel": tname,
                            "NI_ChannelName": c.name}
                        if inc is not None and t.size:
                            props["wf_increment"] = inc
                            props["wf_start_offset"] = float(t[0])
                            props["wf_samples"] = int(t.size)
                            props["wf_xunit_string"] = "s"
                            if start is not None:
                                props["wf_start_time"] = np.datetime64(
                                    (start + _dt.timedelta(seconds=float(t[0])))
                                    .astimezone(_dt.timezone.utc).replace(tzinfo=None), "us")
                        ok = c.valid[a:e]
                        if not ok.all():
                            props["valid_channel"] = f"{c.name} valid"
                        chans.append(ChannelObject(gname, c.name, c.value[a:e], properties=props))
                        if not ok.all():
                            chans.append(ChannelObject(gname, f"{c.name} valid", ok.astype(np.uint8),
                                                       properties={"description": "1 = a real "
                                                                   f"reading of {c.name}, 0 = flagged"}))
                if chans:
                    objs.append(GroupObject(gname, properties=gprops))
                    objs.extend(chans)
        w.write_segment(objs)
    return out


# -- CSV and parquet (pandas) -----------------------------------------------------------------------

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
            if t.kind == g.kind and t.time_s.shape == g.time_s.shape and np.array_equal(
                    t.time_s, g.time_s) and np.array_equal(t.step, g.step):
                out[k] = Table(t.name, t.kind, t.time_s, t.step, t.channels + g.channels,
                               t.acquisitions + (g.acquisition,))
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
    lines = [f"# meha-rig session {data.path.name}: {KIND_LABEL.get(t.kind, t.kind)} samples, "
             f"{rate_text(t.time_s)} ({', '.join(t.acquisitions)})"]
    if data.crashed:
        lines.append(f"# CRASHED session: {data.reason}")
    for c in t.channels:
        lines.append(f"# {c.name} [{c.units}]: {c.source.describe()}")
    for k, v in data.provenance.items():
        lines.append(f"# {k}: {str(v).replace(chr(10), ' ')}")
    return lines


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
    return paths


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
        fields = [f.with_metadata({b"unit": units.get(f.name, "").encode(),
                                   b"description": desc.get(f.name, "").encode()})
                  for f in tab.schema]
        meta = dict(tab.schema.metadata or {})
        meta[b"meha_rig"] = json.dumps({"session": data.path.name, "kind": KIND_LABEL.get(
            t.kind, t.kind), "acquisitions": list(t.acquisitions), "status": data.status,
            "crashed": data.crashed, "reason": data.reason, "provenance": data.provenance,
            "steps": [json.loads(_step_comment(b)) for b in data.steps]}).encode()
        tab = tab.cast(pa.schema(fields, metadata=meta))
        pq.write_table(tab, p)
        paths.append(p)
    return paths


# -- entry point ------------------------------------------------------------------------------------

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


def export_session(path: str | os.PathLike, fmt: str, out: str | os.PathLike | None = None,
                   steps: Sequence[int] | None = None,
                   kinds: Sequence[str] = ("channels", "model", "residual")) -> tuple[ExportData, list[Path]]:
    from rig import session as S
    p = Path(path)
    sess = S.open_or_raise(p, ExportError)
    with sess:
        data = collect(sess, steps, kinds)
    if not data.groups:
        raise ExportError(f"{p}: nothing to export (no samples of {', '.join(KIND_LABEL.get(k, k) for k in kinds)} "
                          f"in the selected steps)")
    return data, write(data, fmt, Path(out) if out else default_out(p, fmt))
