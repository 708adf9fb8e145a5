"""Reading a session for export (`collect`): its channels through the session reader, each
named with its instrument, bus and address from the session's stored rig file
(`channel_sources`), grouped by acquisition and time base; its steps, provenance and files. And
the command line's step and kind selections (`parse_steps`, `parse_kinds`).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np

from rig.offline.export_data import (
    KIND_LABEL,
    KIND_NAMES,
    ChannelData,
    ChannelSource,
    ExportData,
    ExportError,
    Group,
    StepBound,
    result_units,
)

if TYPE_CHECKING:
    from rig.session import Session

# -- sources, from the rig file stored in the session ----------------------------------------------


def channel_sources(rig_text: str | None) -> dict[str, ChannelSource]:
    """Measured channel -> its instrument, bus and address, from the session's stored rig file
    (the built-in simulated rig's when the session has none)."""
    import yaml

    from drivers.bench.rigfile import RigConfig, builtin_path

    text = rig_text if rig_text else builtin_path().read_text()
    try:
        cfg = RigConfig.model_validate(yaml.safe_load(text))
    except Exception:  # noqa: BLE001 - an old or foreign rig file: the sources stay unnamed
        return {}
    can = "CAN (CANopen)"
    out: dict[str, ChannelSource] = {
        str(ch): ChannelSource("can_sync", "pressure transmitter", can, f"node 0x{nid:02X}")
        for ch, nid in cfg.pressure.nodes.items()
    }
    pos = f"node 0x{cfg.position.node_id:02X}"
    out["x_L"] = ChannelSource("can_sync", "position sensor (position)", can, pos)
    out["v_L"] = ChannelSource("can_sync", "position sensor (velocity)", can, pos)
    cm = cfg.current_monitor
    if cm is not None:
        nid = f"node 0x{cm.node_id:02X}"
        out["i_coil"] = ChannelSource(
            "analog_input",
            "analog-input module, amplifier current monitor",
            can,
            f"{nid} input {cm.inputs[0]}",
        )
        out["u_coil"] = ChannelSource(
            "analog_input",
            "analog-input module, amplifier voltage monitor",
            can,
            f"{nid} input {cm.inputs[1]}",
        )
    fm = cfg.flowmeter
    if fm is not None:
        rm = fm.register_map()
        bus = "RS-485 (Modbus RTU)"
        dev = f"device {fm.device_id}"
        out["flow"] = ChannelSource(
            "flowmeter",
            f"flow meter {fm.preset} (volume flow)",
            bus,
            f"{dev} register {rm.volume_flow.address} (PDU)",
        )
        out["volume"] = ChannelSource(
            "flowmeter",
            f"flow meter {fm.preset} (totaliser)",
            bus,
            f"{dev} register {rm.totalizer.address} (PDU)",
        )
    return out


def _source_for(kind: str, name: str, sources: Mapping[str, ChannelSource]) -> ChannelSource:
    if kind == "model":
        return ChannelSource("twin", f"live model (twin) prediction of {name}", "model", "")
    if kind == "residual":
        return ChannelSource(
            "twin", f"residual: measured {name} minus the live model's", "model", ""
        )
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
            raise ExportError(
                f"--steps {text!r}: '{part}' is not a step index or a range "
                f"(allowed: indices >= 0 and ranges, e.g. 0,2,5-7)"
            )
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
            raise ExportError(
                f"--kinds {text!r}: '{k}' is not a kind (allowed: {', '.join(KIND_NAMES)})"
            )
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
    for k in (
        "protocol",
        "started",
        "ended",
        "operator",
        "layout_version",
        "package_version",
        "git_commit",
        "host",
        "python",
        "h5py_version",
        "hdf5_version",
        "rig_name",
        "rig_simulated",
        "fast",
        "n_steps",
        "steps_done",
        "samples",
        "flow_area_m2",
        "settle_includes_ramp",
    ):
        v = meta.get(k)
        if isinstance(v, (bool, int, float, str)) and not isinstance(v, type(None)):
            prov[k] = v
    prov["status"] = str(session.status)
    prov["crashed"] = bool(session.crashed)
    prov["reason"] = str(session.reason or "")
    if session.crashed:
        prov["note"] = (
            "this session CRASHED: its writer stopped without closing it (killed or "
            "power lost); it holds every completed step and the samples up to the "
            "last flush; a step without a summary row is 'incomplete'"
        )
    for name, h in sorted((meta.get("sha256") or {}).items()):
        prov[f"sha256_{name}"] = str(h)
    for k in ("identities", "limits_in_force"):
        if isinstance(meta.get(k), str):
            prov[k] = meta[k]
    prov["session_file"] = data_path.name
    known = getattr(session, "file_sha256", None)  # a session not read from a file says it
    prov["session_sha256"] = known if isinstance(known, str) else _sha256(data_path)
    prov["exported_by"] = f"meha-rig {__version__} rig export"
    prov["exported_at"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    return prov


def _step_bounds(session: "Session", wanted: Sequence[int]) -> list[StepBound]:
    summ = session.summary
    rows = {int(i): r for i, r in summ.iterrows()} if len(summ) else {}
    infos = {s.index: s for s in session.steps}
    sus = session.suspensions
    held = {
        i: tuple(
            (float(a), float(b))
            for a, b in zip(sus["t0_s"][sus["step"] == i], sus["t1_s"][sus["step"] == i])
        )
        for i in wanted
    }
    out = []
    for i in wanted:
        info = infos[i]
        r = rows.get(i)
        get = lambda k, r=r: _num(r[k]) if r is not None and k in r.index else math.nan  # noqa: E731
        out.append(
            StepBound(
                index=i,
                status=info.status,
                t_start_s=get("t_start_s"),
                t_end_s=get("t_end_s"),
                measure_start_s=get("measure_start_s"),
                measure_end_s=get("measure_end_s"),
                setpoints=dict(info.setpoints),
                label=str(info.attrs.get("label", "") or ""),
                suspended=held[i],
                results={k: get(k) for k in result_units() if r is not None and k in r.index},
            )
        )
    return out


@dataclass
class _Bucket:
    time_s: np.ndarray
    step: np.ndarray
    channels: list[ChannelData] = field(default_factory=list)


def _wanted_steps(session: "Session", steps: Sequence[int] | None) -> list[int]:
    """The steps to export: those given (each must be in the session), or every step that ran."""
    infos = {s.index: s for s in session.steps}
    if steps is None:
        return [i for i, s in sorted(infos.items()) if s.status != "not run"]
    bad = [i for i in steps if i not in infos]
    if bad:
        raise ExportError(
            f"{session.path}: --steps: step {bad[0]} is not in this session "
            f"(allowed: 0..{max(infos) if infos else -1})"
        )
    return [i for i in steps]


def _channel_over_steps(
    session: "Session", wanted: Sequence[int], name: str, kind: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """One channel's (time, value, valid, step) over the wanted steps, or None if it has no
    samples in them."""
    ts, vs, oks, st = [], [], [], []
    for i in wanted:
        try:
            c = session.channel(i, name, kind)
        except KeyError:
            continue
        ts.append(c.t_s)
        vs.append(c.value)
        oks.append(c.valid)
        st.append(np.full(c.t_s.size, i, np.int32))
    if not ts:
        return None
    t = np.concatenate(ts)
    if t.size == 0:
        return None
    return t, np.concatenate(vs), np.concatenate(oks), np.concatenate(st)


def _kind_groups(
    session: "Session",
    wanted: Sequence[int],
    kind: str,
    units: Mapping[str, str],
    sources: Mapping[str, ChannelSource],
) -> list[Group]:
    """The groups of one kind of series: channels of one acquisition on exactly the same stamps
    share a group."""
    buckets: dict[tuple[str, int], _Bucket] = {}
    signatures: dict[str, list[bytes]] = {}
    for name in units:
        src = _source_for(kind, name, sources)
        got = _channel_over_steps(session, wanted, name, kind)
        if got is None:
            continue
        t, v, ok, st = got
        sig = t.tobytes()
        keyset = signatures.setdefault(src.acquisition, [])
        if sig in keyset:
            k = keyset.index(sig)
        else:
            keyset.append(sig)
            k = len(keyset) - 1
        b = buckets.setdefault((src.acquisition, k), _Bucket(t, st))
        b.channels.append(
            ChannelData(
                name, units[name], src, np.ascontiguousarray(v, dtype=np.float64), ok.astype(bool)
            )
        )
    groups = []
    for (acq, k), b in buckets.items():
        label = KIND_LABEL.get(kind, kind)
        gname = f"{label}_{acq}" + (f"_{'_'.join(c.name for c in b.channels)}" if k else "")
        groups.append(
            Group(
                kind,
                acq,
                gname,
                np.ascontiguousarray(b.time_s, dtype=np.float64),
                b.step,
                tuple(b.channels),
            )
        )
    return groups


def collect(
    session: "Session",
    steps: Sequence[int] | None = None,
    kinds: Sequence[str] = ("channels", "model", "residual"),
) -> ExportData:
    """Everything the writers need, read through the session reader. Steps without data (not
    run) are left out; a crashed session's incomplete step is kept."""
    wanted = _wanted_steps(session, steps)
    declared = session.channels
    sources = channel_sources(session.files.get("rig.yaml"))
    groups: list[Group] = []
    for kind in kinds:
        groups += _kind_groups(session, wanted, kind, declared.get(kind, {}), sources)
    return ExportData(
        path=Path(session.path),
        status=str(session.status),
        crashed=bool(session.crashed),
        reason=str(session.reason or ""),
        started=session.started,
        provenance=_provenance(session, Path(session.path)),
        files=dict(session.files),
        steps=tuple(_step_bounds(session, wanted)),
        groups=tuple(groups),
    )
