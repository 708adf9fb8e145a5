"""The session's records as pandas DataFrames, for the reader: /summary (a row per ended step),
/events (their whole messages from /event_text), the live twin's residual windows (parsed
from their events) and a step's channels joined on time.
"""

from __future__ import annotations

import json
import math
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from rig.session.layout import _EVENT_DT, _text, field_names
from drivers.core.blocks import Block

if TYPE_CHECKING:  # (pandas is imported where a frame is made: a run's writer never needs it)
    import pandas as pd


def summary_frame(arr: np.ndarray, units: Mapping[str, str]) -> pd.DataFrame:
    """/summary's records, indexed by step, texts decoded, units in `df.attrs['units']`."""
    import pandas as pd

    df = (
        pd.DataFrame.from_records(arr)
        if arr.size
        else pd.DataFrame(
            {
                n: pd.Series(dtype=arr.dtype[n].str if arr.dtype[n].kind != "S" else object)
                for n in field_names(arr.dtype)
            }
        )
    )
    for c in df.columns:
        if arr.dtype[c].kind == "S":
            df[c] = [_text(x) for x in df[c]]
    df = df.set_index("index")
    df.attrs["units"] = dict(units)
    return df


def events_frame(arr: np.ndarray, text: bytes | None) -> pd.DataFrame:
    """/events' records, texts decoded; with /event_text's bytes (layout 2 on) each message in
    full (layout 1 files keep their first 256 bytes only)."""
    import pandas as pd

    names = list(arr.dtype.names or field_names(_EVENT_DT))
    df = pd.DataFrame.from_records(arr) if arr.size else pd.DataFrame(columns=names)
    for c in ("time", "kind", "message"):
        if arr.size:
            df[c] = [_text(x) for x in df[c]]
    if text is not None:
        full = []
        for m, o, nb in zip(df["message"], arr["text_offset"], arr["text_bytes"]):
            chunk = text[int(o) : int(o) + int(nb)]
            full.append(chunk.decode("utf-8", "replace") if len(chunk) == nb else m)
        df["message"] = full
    return df.drop(columns=[c for c in ("text_offset", "text_bytes") if c in df.columns])


def residual_windows_frame(
    events: pd.DataFrame | None, residual_units: Mapping[str, str]
) -> pd.DataFrame:
    """The rows of the `residual_windows` events (a JSON list each; None: no events), units in
    `df.attrs['units']` (s for t0_s, t1_s; the residual channel's for its columns)."""
    import pandas as pd

    rows: list[dict[str, Any]] = []
    msgs = [] if events is None else events.loc[events["kind"] == "residual_windows", "message"]
    for msg in msgs:
        try:
            rows.extend(json.loads(msg))
        except ValueError:
            continue
    df = pd.DataFrame(rows)
    units = {}
    for c in df.columns:
        base = c.rsplit("_", 1)[0]
        if c in ("t0_s", "t1_s"):
            units[c] = "s"
        elif c.endswith("_En") or c == "U_model_known":  # E_n (rig.live.window_en): a ratio
            units[c] = "1"
        elif base in residual_units:
            units[c] = residual_units[base]
    df.attrs["units"] = units
    return df


def channels_frame(chans: Sequence[Block], mask_invalid: bool = True) -> pd.DataFrame:
    """A step's channels as one DataFrame: index `time_s`, a column each (units in
    `df.attrs['units']`), invalid samples NaN unless mask_invalid=False; channels on different
    time bases joined on time (NaN where a channel has no sample)."""
    import pandas as pd

    units = {c.channel: c.units for c in chans}
    if not chans:
        df = pd.DataFrame(index=pd.Index([], name="time_s", dtype="f8"))
    else:
        vals = {}
        for c in chans:
            v = c.value.copy()
            if mask_invalid:
                v[~c.valid] = np.nan
            vals[c.channel] = v
        t0 = chans[0].t_s
        if all(c.t_s.shape == t0.shape and np.array_equal(c.t_s, t0) for c in chans):
            df = pd.DataFrame(vals, index=pd.Index(t0, name="time_s"))
        else:
            series = []
            for c in chans:
                s = pd.Series(vals[c.channel], index=c.t_s, name=c.channel)
                series.append(s[~s.index.duplicated(keep="last")])
            df = pd.concat(series, axis=1).sort_index()
            df.index.name = "time_s"
    df.attrs["units"] = units
    return df


SUSPENSION_COLUMNS = ("step", "t0_s", "t_hold_s", "t1_s", "cause", "ended", "hold")


def suspensions_frame(events: pd.DataFrame) -> pd.DataFrame:
    """The run's suspensions: the `suspension` events (a JSON record each, written as a
    suspension ends) and, for a `suspended` event with no record (the writer stopped while
    suspended), a row with t1_s NaN and `ended` 'open'. Units: s for the times."""
    import pandas as pd

    rows: list[dict[str, Any]] = []
    for msg in events.loc[events["kind"] == "suspension", "message"]:
        try:
            rows.append({k: v for k, v in json.loads(msg).items() if k in SUSPENSION_COLUMNS})
        except (ValueError, AttributeError):
            continue
    seen = {round(float(r.get("t0_s", math.nan)), 9) for r in rows}
    sus = events.loc[events["kind"] == "suspended"]
    for t, step, msg in zip(sus["t_s"], sus["step"], sus["message"]):
        if round(float(t), 9) not in seen:
            rows.append(
                {
                    "step": int(step),
                    "t0_s": float(t),
                    "t_hold_s": math.nan,
                    "t1_s": math.nan,
                    "cause": str(msg),
                    "ended": "open",
                }
            )
    df = pd.DataFrame(rows, columns=list(SUSPENSION_COLUMNS))
    df.attrs["units"] = {"t0_s": "s", "t_hold_s": "s", "t1_s": "s"}
    return df.sort_values("t0_s").reset_index(drop=True) if len(df) else df


#: the columns of `Session.safe_state_attempts`
SAFE_ATTEMPT_COLUMNS = ("t_s", "when", "part", "attempt", "t_start_ms", "t_end_ms", "ok", "error")


def safe_attempts_frame(events: pd.DataFrame) -> pd.DataFrame:
    """Every attempt of every safe state of the run: the `safe_state_attempts` events (a JSON
    record per safe state: `when`, its `attempts`), one row per attempt, with the event's rig
    time `t_s`. Units: ms for the times since the safe state began, s for t_s."""
    import pandas as pd

    rows: list[dict[str, Any]] = []
    ev = events.loc[events["kind"] == "safe_state_attempts"]
    for t, msg in zip(ev["t_s"], ev["message"]):
        try:
            rec = json.loads(msg)
            for a in rec["attempts"]:
                rows.append({"t_s": float(t), "when": rec["when"], **a})
        except (ValueError, KeyError, TypeError, AttributeError):
            continue
    df = pd.DataFrame(rows, columns=list(SAFE_ATTEMPT_COLUMNS))
    df.attrs["units"] = {"t_s": "s", "t_start_ms": "ms", "t_end_ms": "ms"}
    return df
