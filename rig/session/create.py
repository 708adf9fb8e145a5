"""Setting up a new session file from the plan, before SWMR is switched on (nothing can be
created after): the root attributes (provenance), the texts under /meta, the records /state,
/summary, /events and /event_text, and every step's group with its tables (through h5py's
low-level API, with shared property lists: a few thousand objects in ~0.1 s).
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import json
import os
import socket
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

import h5py
import numpy as np

from rig.session.counts import EXACT, MISSING, model_step
from rig.session.layout import (
    DEFAULT_RATE_HZ,
    LAYOUT_VERSION,
    NOT_WRITTEN,
    Clock,
    _iso,
    _step_seconds,
    _table_name,
    _value_field,
    chunk_samples_for,
    field_names,
)
from rig.session.naming import sanitize_name
from rig.session.tables import _Chan, _Maker, _Table
from rig.session.times import REST, TICK, TICKS_ATTR, ticks_text

_K = TypeVar("_K", bound=tuple)
_V = TypeVar("_V")


@functools.cache
def package_version() -> str:
    """This package's version (once per process: importlib.metadata scans every distribution)."""
    try:
        from importlib.metadata import version

        return version("meha-rig")
    except Exception:  # noqa: BLE001
        try:
            from rig import __version__

            return __version__
        except Exception:  # noqa: BLE001
            return ""


@functools.cache
def git_commit() -> str:
    """The commit of the source tree this package runs from, if it is a git checkout (once per
    process, at its first session: a `git` subprocess each session was ~3 CPU ms of it)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=3,
            check=False,
        )
        return out.stdout.strip() if out.returncode == 0 else ""
    except (OSError, subprocess.SubprocessError):
        return ""


def _as_text(v: str | bytes | os.PathLike) -> tuple[str, str]:
    """-> (text, source path or '')"""
    if isinstance(v, os.PathLike):
        p = Path(v)
        return p.read_bytes().decode("utf-8"), str(p)
    if isinstance(v, bytes):
        return v.decode("utf-8"), ""
    return str(v), ""


def meta_files(
    protocol_text: str | bytes | os.PathLike | None,
    rig_text: str | bytes | os.PathLike | None,
    params_text: str | bytes | os.PathLike | None,
    meta: Mapping[str, str | bytes | os.PathLike] | None,
) -> dict[str, str | bytes | os.PathLike]:
    """The texts stored under /meta, by their file name there."""
    files: dict[str, str | bytes | os.PathLike] = {}
    if protocol_text is not None:
        files["protocol.yaml"] = protocol_text
    if rig_text is not None:
        files["rig.yaml"] = rig_text
    if params_text is not None:
        files["parameters.yaml"] = params_text
    for k, v in (meta or {}).items():
        files[sanitize_name(k, "meta")] = v
    return files


@dataclass(frozen=True)
class Provenance:
    """What the root attributes say about the session besides its layout."""

    protocol_name: str
    started: _dt.datetime
    operator: str
    git_commit: str | None  # None: the commit of this source tree
    n_steps: int
    kinds: Mapping[str, Mapping[str, str]]
    results: Mapping[str, str]
    attrs: Mapping[str, Any]


def write_root_attrs(f: h5py.File, p: Provenance) -> None:
    a = f.attrs
    a["layout"] = "meha-rig session"
    a["layout_version"] = LAYOUT_VERSION
    a["protocol"] = p.protocol_name
    a["started"] = _iso(p.started)
    a["status_dataset"] = "/state"  # status, reason, ended live there (see docs)
    a["operator"] = str(p.operator)
    a["package_version"] = package_version()
    a["git_commit"] = git_commit() if p.git_commit is None else p.git_commit
    a["host"] = socket.gethostname()
    a["pid"] = os.getpid()
    a["python"] = sys.version.split()[0]
    a["h5py_version"] = h5py.version.version
    a["hdf5_version"] = h5py.version.hdf5_version
    a["n_steps"] = p.n_steps
    a["channels"] = json.dumps(p.kinds)
    a["results"] = json.dumps(p.results)
    for k, v in p.attrs.items():
        a[str(k)] = v


def write_meta(f: h5py.File, files: Mapping[str, str | bytes | os.PathLike]) -> None:
    m = f.create_group("meta")
    for name, v in files.items():
        text, src = _as_text(v)
        raw = text.encode("utf-8")
        # one fixed-length UTF-8 string, compressed (a variable-length string would sit
        # uncompressed in HDF5's global heap); h5dump shows it as the text
        ds = m.create_dataset(
            name,
            shape=(1,),
            chunks=(1,),
            dtype=h5py.string_dtype("utf-8", max(1, len(raw))),
            compression="gzip",
            compression_opts=9,
            fletcher32=True,
        )
        ds[0] = raw
        ds.attrs["sha256"] = hashlib.sha256(text.encode("utf-8")).hexdigest()
        ds.attrs["bytes"] = len(text.encode("utf-8"))
        ds.attrs["source"] = src


@dataclass(frozen=True)
class StepsPlan:
    """What every step's group holds: the steps, the channels by kind, each channel's clock and
    stored width, the clocks, the longest chunk and the deflate level."""

    steps: Sequence[Mapping[str, Any]]
    kinds: Mapping[str, Mapping[str, str]]
    clock_of: Mapping[str, str]
    clocks: Mapping[str, Clock]
    dtypes: Mapping[str, str]
    chunk_samples: int
    deflate_level: int
    #: measured channel -> (scale, offset): stored as counts (rig.session.counts)
    quanta: Mapping[str, tuple[float, float]] = field(default_factory=dict)


def _table_members(sp: StepsPlan) -> dict[str, list[tuple[str, str]]]:
    """table name -> its (kind, channel)s: one table per clock (measured) and one per clock for
    the twin's model and residual series (both are given at the same instants)."""
    tables: dict[str, list[tuple[str, str]]] = {}
    for kind, chans in sp.kinds.items():
        scope = "channels" if kind == "channels" else "twin"
        for name in chans:
            tables.setdefault(_table_name(scope, sp.clock_of[name]), []).append((kind, name))
    return tables


def _table_layout(
    sp: StepsPlan, tname: str, members: list[tuple[str, str]]
) -> tuple[np.dtype, np.ndarray, float]:
    """A table's record (time, values, validities), its fill and its clock's rate."""
    counted = [n for k, n in members if k == "channels" and n in sp.quanta]
    fields: list[tuple[str, str]] = [(TICK, "<i8"), (REST, "<f8")]  # the stamps (times.py)
    fields += [
        (_value_field(k, n), "<i4" if n in counted else "<" + sp.dtypes[n]) for k, n in members
    ]
    fields += [(_value_field(k, n) + ":valid", "u1") for k, n in members]
    fields += [(n + EXACT, "<f8") for n in counted]
    dt = np.dtype(fields)
    fill = np.zeros((), dt)
    for fname in field_names(dt):
        fill[fname] = (
            NOT_WRITTEN
            if fname.endswith(":valid")
            else MISSING
            if fname in counted
            else 0
            if fname == TICK
            else np.nan
        )
    ck = sp.clocks.get(tname.split(".", 1)[1])
    return dt, fill, ck.rate_hz if ck else DEFAULT_RATE_HZ


def _step_attrs(gid: h5py.h5g.GroupID, i: int, sd: Mapping[str, Any]) -> None:
    ga = h5py.AttributeManager(h5py.Group(gid))
    for k, v in sd.items():
        if v is None:
            continue
        if isinstance(v, (list, tuple, dict)):
            ga[k] = json.dumps(list(v) if isinstance(v, tuple) else v)
        else:
            ga[k] = v
    ga["index"] = i
    del ga


def create_steps(
    f: h5py.File, sp: StepsPlan, sname: Callable[[int], str]
) -> tuple[dict[tuple[int, str], _Table], dict[tuple[int, str, str], _Chan]]:
    """/steps/<sname(i)> for every step, its attributes and its tables; -> the tables by (step,
    table name) and the channels by (step, kind, channel), as the writer fills them."""
    mk = _Maker(sp.deflate_level)
    tables: dict[tuple[int, str], _Table] = {}
    chans: dict[tuple[int, str, str], _Chan] = {}
    members_of = _table_members(sp)
    layouts = {tname: _table_layout(sp, tname, m) for tname, m in members_of.items()}
    # each table's stamps in ticks of its clock's period (times.py), the periods once
    tick_s = {tname: 1.0 / rate for tname, (_dt, _fill, rate) in layouts.items()}
    f.attrs[TICKS_ATTR] = ticks_text(tick_s)
    mk.group(f.id, "types").close()  # the tables' record types, committed (tables._Maker)
    steps_g = mk.group(f.id, "steps")
    steps_of = {ch: model_step(q[0]) for ch, q in sp.quanta.items()}  # a counted channel's model
    for i, sd in enumerate(sp.steps):
        name = sname(i)
        gid = mk.group(steps_g, name)
        _step_attrs(gid, i, sd)
        seconds = _step_seconds(sd)
        for tname, members in members_of.items():
            dt, fill, rate = layouts[tname]
            mk.table(gid, tname, dt, fill, chunk_samples_for(seconds, rate, sp.chunk_samples))
            tb = _Table(f"/steps/{name}/{tname}", dt, fill, members, tick_s[tname])
            tables[(i, tname)] = tb
            for kind, ch_name in members:
                vf = _value_field(kind, ch_name)
                ch = _Chan(
                    f"/steps/{name}/{kind}/{ch_name}",
                    sp.kinds[kind][ch_name],
                    tb,
                    vf,
                    vf + ":valid",
                    np.dtype(sp.dtypes[ch_name]),
                    sp.quanta.get(ch_name) if kind == "channels" else None,
                    steps_of.get(ch_name) if kind == "model" else None,
                )
                chans[(i, kind, ch_name)] = ch
                tb.chans.append(ch)
        gid.close()
    steps_g.close()
    return tables, chans


def by_step(
    items: Mapping[_K, _V], keep: Callable[[_K], bool] = lambda key: True
) -> tuple[dict[int, list[_V]], dict[int, list[_K]]]:
    """create_steps' tables or channels by step (their key's first element): the objects (those
    `keep` keeps) and every key, so that a step's end and a flush touch its own tables only (not
    every step's: a soak's 8000-step plan made each step's end and each flush scan 10^5
    entries)."""
    objs: dict[int, list[_V]] = {}
    keys: dict[int, list[_K]] = {}
    for key, obj in items.items():
        keys.setdefault(key[0], []).append(key)
        if keep(key):
            objs.setdefault(key[0], []).append(obj)
    return objs, keys
