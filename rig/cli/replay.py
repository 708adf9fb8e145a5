"""`rig replay SESSION.h5`: stream a recorded session to rerun the way `rig run` streams it live
(rig/live/stream.py, docs/rerun.md): per step the step boundary and setpoints, the measured channels
and, where the session has them, the model and residual series; then the sweep curve from the
session's summary."""

from __future__ import annotations

import math
import re
import time
import warnings
from pathlib import Path
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import click

from rig.cli.errors import RigUsageError
from rig.cli.rerun_rate import DEFAULT_HZ, rerun_rate_hz, rerun_rate_option

if TYPE_CHECKING:
    import pandas as pd

    from drivers.core.blocks import Block

    from rig.live.stream import Stream
    from rig.live.stream_sink import StreamStats
    from rig.session import StepInfo
    from rig.session.reader import Session

#: summary columns tried, in order, for the measured and the model mean flow (SI, m^3/s)
MEASURED_FLOW_COLUMNS = ("flow_mean_m3_s", "flow_mean", "q_mean")
_MODEL_FLOW_RE = re.compile(r"^(model_flow|flow_model)(_mean)?(_m3_s)?$")


def sweep_axis(steps: Sequence[StepInfo]) -> str | None:
    """The swept variable of a session: the setpoint with the most distinct values over its
    steps (ties: the one that changes most often from step to step); None if none varies."""
    best, key = None, (1, -1)
    for ax in ("frequency_hz", "vpp_v", "bias_v", "accumulator_pa", "load_kg"):
        vals = [s.setpoints.get(ax) for s in steps if ax in s.setpoints]
        if not vals:
            continue
        distinct = len(set(vals))
        changes = sum(1 for a, b in zip(vals, vals[1:]) if a != b)
        if (distinct, changes) > key and distinct > 1:
            best, key = ax, (distinct, changes)
    return best


def flow_columns(summary: pd.DataFrame) -> tuple[str | None, str | None]:
    """(measured, model) mean-flow columns of a summary table, or None."""
    cols = list(summary.columns)
    meas = next((c for c in MEASURED_FLOW_COLUMNS if c in cols), None)
    model = next((c for c in cols if _MODEL_FLOW_RE.match(c)), None)
    return meas, model


def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def replay_session(path: str | Path, stream: Stream, axis: str | None = None) -> dict[str, int]:
    """Stream session `path` into `stream` (a rig.live.stream.Stream). Returns counts per kind."""
    from rig import session as S

    counts = {"measured": 0, "model": 0, "residual": 0, "steps": 0, "sweep_points": 0}
    with S.open(path) as s:
        steps = s.steps
        summary = s.summary
        for st in steps:
            have = s.step_channels(st.index)  # kind -> channels, whatever the layout
            t0 = _finite(summary.loc[st.index, "t_start_s"]) if st.index in summary.index else None
            blocks_by_kind = _step_blocks(s, st.index, have)
            if t0 is None:
                firsts = [b.t_s[0] for bl in blocks_by_kind.values() for b in bl]
                t0 = min(firsts) if firsts else None
            if st.status == "not run" and not any(blocks_by_kind.values()):
                continue
            stream.log_step(st.index, st.setpoints, t_s=t0, label=str(st.attrs.get("label", "")))
            counts["steps"] += 1
            for k, blocks in blocks_by_kind.items():
                stream.log_blocks(k, blocks)
                counts["measured" if k == "channels" else k] += sum(len(b) for b in blocks)
            if st.index in summary.index:
                row = summary.loc[st.index]
                stream.log_step_end(
                    st.index,
                    str(row["status"]),
                    t_s=_finite(row["t_end_s"]),
                    reason=str(row.get("reason", "")),
                )
            elif st.status not in ("not run",):
                stream.log_step_end(st.index, st.status, t_s=None)
        counts["sweep_points"] += _log_sweep_curve(stream, steps, summary, axis)
    return counts


def _step_blocks(
    s: Session, index: int, have: Mapping[str, Sequence[str]]
) -> dict[str, list[Block]]:
    """Step `index`'s recorded blocks of session `s` (the reader's channels are Blocks), by kind
    (channels, model, residual: those in `have`, kind -> channel names), the empty ones left out."""
    return {
        k: [b for b in (s.channel(index, n, kind=k) for n in have[k]) if b.t_s.size]
        for k in ("channels", "model", "residual")
        if k in have
    }


def _log_sweep_curve(
    stream: Stream, steps: Sequence[StepInfo], summary: pd.DataFrame, axis: str | None
) -> int:
    """The sweep curve (measured and modelled flow against the swept setpoint, `axis` or the
    steps' own), from the summary, into `stream`; the number of points logged."""
    from model.units import M3S_TO_LPM

    axis = axis or sweep_axis(steps)
    meas, model = flow_columns(summary)
    if not (axis and meas):
        return 0
    n = 0
    by_index = {st.index: st for st in steps}
    for i, row in summary.iterrows():
        step = by_index.get(int(i))
        m = _finite(row[meas])
        if step is None or axis not in step.setpoints or m is None:
            continue
        x = float(step.setpoints[axis])
        mo = _finite(row[model]) if model else None
        stream.log_sweep_point(
            axis,
            x,
            m * M3S_TO_LPM,
            None if mo is None else mo * M3S_TO_LPM,
            step=int(i),
            t_s=_finite(row["t_end_s"]),
        )
        n += 1
    return n


@click.command("replay")
@click.argument("session_file", metavar="SESSION.h5", type=click.Path(dir_okay=False))
@click.option(
    "--rerun",
    "sink",
    type=click.Choice(["spawn", "save", "connect", "serve", "off"]),
    default=None,
    help="where to stream: spawn a viewer (default with a display), save "
    "an .rrd (default without), connect to --url, serve for remote "
    "viewers, or off",
)
@click.option(
    "--url",
    default=None,
    help="for --rerun connect: rerun+http://HOST:PORT/relay (/proxy before rerun 0.47)",
)
@click.option(
    "--out",
    "out",
    type=click.Path(dir_okay=False),
    default=None,
    help="for --rerun save: the .rrd (default: beside SESSION.h5 as SESSION.replay.rrd; "
    "the run's own SESSION.rrd is left as it is)",
)
@click.option(
    "--bind",
    default="127.0.0.1",
    show_default=True,
    help="for --rerun serve: the address to listen on (0.0.0.0 = every interface)",
)
@click.option("--port", type=int, default=None, help="for --rerun serve: port (default 9876)")
@click.option(
    "--axis",
    default=None,
    help="the swept setpoint for the sweep curve (default: the one with the most distinct values)",
)
@click.option(
    "--serve-seconds",
    type=float,
    default=None,
    help="for --rerun serve: stop serving after this long (default: until Ctrl-C)",
)
@rerun_rate_option  # (the same default as rig run's: a replay's .rrd is the run's size)
def replay(
    session_file: str,
    sink: str | None,
    url: str | None,
    out: str | None,
    bind: str,
    port: int | None,
    axis: str | None,
    serve_seconds: float | None,
) -> None:
    """Stream a recorded session to rerun, the way `rig run` streams it live: measured channels,
    model and residual series where the session has them, step boundaries and setpoints, and
    the sweep curve from the summary. At `rig run`'s rate by default (the series' min/max
    envelope); --rerun-rate full sends every sample the session has."""
    from rig.live import stream as R

    p = Path(session_file)
    channels = _session_channels(p)
    stream = _open_stream(
        p,
        sink or R.default_sink(),
        url=url,
        out=out,
        bind=bind,
        port=port,
        channels=channels,
        rate_hz=rerun_rate_hz(),
    )
    t0 = time.perf_counter()
    try:
        counts, broken = _replay_and_serve(p, stream, axis, serve_seconds)
    finally:
        st = stream.close(timeout=60)
    if broken is not None:
        from rig import session as S

        if isinstance(broken, S.SessionFileError):
            raise RigUsageError(str(broken))
        raise RigUsageError(
            f"{p}: cannot read the session ({type(broken).__name__}: "
            f"{str(broken).splitlines()[0] if str(broken) else ''})"
        )
    if counts is not None:
        click.echo(
            f"{p.name}: {counts['steps']} steps, {counts['measured']} measured, "
            f"{counts['model']} model, {counts['residual']} residual samples, "
            f"{counts['sweep_points']} sweep points in {time.perf_counter() - t0:.1f} s"
        )
    _report_stream(st)


def _session_channels(p: Path) -> dict[str, Any]:
    """The session's channel table, after checking the file; a usage error if it is not one."""
    if not p.is_file():
        raise RigUsageError(f"no such session file: {p}")
    from rig import session as S

    try:
        with S.open(p) as s:
            s.check()  # a damaged file fails here, before anything is streamed
            return {**s.channels.get("channels", {})}
    except S.SessionFileError as e:  # says the file and what is wrong, one line
        raise RigUsageError(str(e)) from None
    except Exception as e:  # noqa: BLE001 - not HDF5, or not a session
        raise RigUsageError(
            f"{p}: not a meha-rig session file ({type(e).__name__}: "
            f"{str(e).splitlines()[0] if str(e) else ''})"
        ) from None


def _open_stream(
    p: Path,
    sink: str,
    *,
    url: str | None,
    out: str | None,
    bind: str,
    port: int | None,
    channels: dict[str, Any],
    rate_hz: float | None = DEFAULT_HZ,
) -> Stream:
    """The rerun stream for the replay of `p`, its notes printed as warnings, and, when serving,
    the address once it listens."""
    from rig.live import stream as R

    if sink == "connect" and not url:
        raise RigUsageError(
            "--rerun connect needs --url rerun+http://HOST:PORT/relay (/proxy before rerun 0.47)"
        )
    # the run's own .rrd is beside the session under its name: a replay saves beside it
    rrd = Path(out) if out else p.with_suffix(".replay.rrd")
    if sink in ("save", "spawn") and rrd.resolve() == p.resolve():
        raise RigUsageError("--out must not be the session file itself")
    saves = sink == "save" or (sink == "spawn" and R.default_sink() == "save")
    if saves and (rrd.exists() or rrd.is_symlink()):
        hint = f"open it with `rerun {rrd}`, or give --out FILE for a new one"
        raise RigUsageError(f"{rrd} exists already (an output is only ever created new): {hint}")
    try:
        with warnings.catch_warnings():  # the notes are printed below
            warnings.simplefilter("ignore", RuntimeWarning)
            stream = R.Stream(
                sink,
                path=rrd if sink in ("save", "spawn") else None,
                url=url,
                bind=bind,
                port=port,
                channels=channels,
                on_full="wait",
                recording_name=f"replay {p.name}",
                rate_hz=rate_hz,
            )
    except ValueError as e:
        raise RigUsageError(str(e)) from None
    for note in stream.notes:
        click.echo(f"warning: {note}", err=True)
    if stream.sink == "serve":
        stream.wait_ready(10)
        if not stream.stats.failed:
            click.echo(
                f"serving {stream.stats.target} (connect a viewer: rerun {stream.stats.target})"
            )
    return stream


def _replay_and_serve(
    p: Path, stream: Stream, axis: str | None, serve_seconds: float | None
) -> tuple[dict[str, int] | None, BaseException | None]:
    """Replay `p` into `stream`, then keep serving if it serves. Returns (counts, the error that
    broke the reading); counts is None after Ctrl-C or a damaged file. The caller closes the
    stream."""
    broken = None
    try:
        try:
            counts = replay_session(p, stream, axis=axis)
        except (KeyError, IndexError, ValueError, OSError) as e:  # a damaged session file
            counts, broken = None, e
        if stream.sink == "serve" and not stream.stats.failed and broken is None:
            click.echo(
                "replayed; serving until Ctrl-C"
                if serve_seconds is None
                else f"replayed; serving for {serve_seconds:g} s"
            )
            deadline = math.inf if serve_seconds is None else time.monotonic() + serve_seconds
            while time.monotonic() < deadline:
                time.sleep(min(0.2, max(0.0, deadline - time.monotonic())))
    except KeyboardInterrupt:
        counts = None
    return counts, broken


def _report_stream(st: StreamStats) -> None:
    """Print where the stream went and what it sent; exit 1 if it did not all reach rerun."""
    where = {
        "save": f"saved to {st.target}",
        "connect": f"sent to {st.target}",
        "serve": f"served at {st.target}",
        "spawn": "sent to the viewer",
        "off": "rerun off",
    }[st.sink]
    env = (
        ""
        if st.rate_hz is None
        else f" (the {st.rate_hz:g} Hz min/max envelope of {st.sent_samples + st.reduced_samples})"
    )
    click.echo(
        f"rerun: {where}; {st.sent_samples} samples sent{env}, {st.invalid_samples} invalid "
        f"not sent, {st.dropped_samples} dropped, {st.errors} errors"
        + (f" (first: {st.first_error})" if st.first_error else "")
    )
    if st.failed or st.errors:
        click.echo("error: the replay did not fully reach rerun (see above)", err=True)
        raise SystemExit(1)
