"""The set-up of `rig run`, before the runner takes over: the clock the run takes, the free space
for its session, the plan printed, the live twin and stream started, the rig connected (a failed
connect recorded as a session), and the teardown of what was made when the set-up is interrupted.
"""

from __future__ import annotations

import os
import time
import traceback
from pathlib import Path
from dataclasses import dataclass
from typing import TYPE_CHECKING

import click

from drivers.core.timings import mark
from rig.cli.rerun_rate import DEFAULT_HZ
from rig.cli.protocols import _dur as _fmt_s  # one duration format for check and run
from rig.cli.stopping import usage

if TYPE_CHECKING:
    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import RigConfig
    from rig.live.residuals import Live
    from rig.protocol.load import RigPlan

__all__ = [
    "choose_clock",
    "check_free_space",
    "print_plan",
    "start_live",
    "connect",
    "record_connect_failure",
    "safe_identities",
    "teardown",
]


@dataclass(frozen=True)
class RunOptions:
    """What `rig run` was asked, read once from its options (their help says what each is)."""

    protocol_file: str
    rig_file: str | None
    out_dir: str
    clock_mode: str | None
    fast: bool
    yes: bool
    rerun: str
    rerun_url: str | None
    rerun_rate_hz: float | None  # None: full rate
    twin: bool
    allow_long: bool
    allow_expired_calibration: bool
    debug: bool


def choose_clock(config: RigConfig, path: Path, clock_mode: str | None, fast: bool) -> str:
    """The clock the run takes (fast, paced or wall) from --clock, --fast and the rig file; a
    usage error where they contradict each other or ask a virtual clock of real hardware."""
    if fast:
        if clock_mode not in (None, "fast"):
            usage(f"--fast and --clock {clock_mode} contradict each other")
        clock_mode = "fast"
    if clock_mode in ("fast", "paced") and not config.simulated:
        opt = "--fast" if fast else f"--clock {clock_mode}"
        usage(
            f"{opt} runs the rig on a virtual clock, which only the simulated rig has: "
            f"{path} describes real hardware (simulated: false). Run without {opt}."
        )
    if clock_mode is None:
        clock_mode = config.simulation.clock if config.simulated and config.simulation else "wall"
    return clock_mode


def check_out_dir(out_dir: str) -> None:
    """--out before anything connects: a directory (or one to be made inside a writable one),
    never a regular file; a usage error naming it otherwise. Nothing is created here."""
    d = Path(out_dir)
    if d.exists() and not d.is_dir():
        usage(f"--out {out_dir}: is a file, not a directory (give the sessions' directory)")
    probe = d
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        usage(f"--out {out_dir}: {probe} is a file, not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        usage(f"--out {out_dir}: {probe} is not writable (permission denied)")


def check_free_space(checked: RigPlan, out_dir: str, twin: bool) -> None:
    """The session file's size at most (rig/session/space.py) against the free space in --out:
    a usage error if it may not fit."""
    from drivers.channels import CHANNEL_UNITS
    from rig import session as S
    from rig.live.twin import CHANNEL_MAP

    plan, config = checked.plan, checked.config
    twin_chans = [c for c in CHANNEL_UNITS if c in CHANNEL_MAP] if twin else []
    space = S.check_free_space(
        out_dir,
        S.estimate_session_bytes(
            plan.steps,
            S.default_clocks(CHANNEL_UNITS, config.can.sync_hz, config.flowmeter.poll_hz),
            model=twin_chans,
            residual=twin_chans,
            texts_bytes=64 << 10,
        ),
    )
    if not space.ok:
        usage(space.message)


def print_plan(checked: RigPlan, clock_mode: str) -> None:
    """The protocol, the rig, the clock and the limits in force, before anything is touched."""
    plan, config = checked.plan, checked.config
    click.echo(
        f"protocol  {plan.name}  ({plan.source})  {len(plan.steps)} steps, "
        f"{_fmt_s(plan.total_s)} of rig time"
    )
    click.echo(f"rig       {config.name}  ({checked.rig_path})")
    if config.simulated:
        click.echo(
            "clock     "
            + {
                "paced": "paced: virtual time, never ahead of real time (slower, "
                "and said so, when this machine cannot keep up)",
                "wall": "wall: real time, the simulated instruments in their own process",
                "fast": "fast: virtual time, as fast as the plant computes",
            }[clock_mode]
        )
    click.echo("limits in force (the stricter of protocol and rig):")
    for line in checked.limits.describe():
        click.echo(line)
    from rig.cli.protocols import suspenders

    for line in suspenders(checked):
        click.echo(line)


def start_live(
    checked: RigPlan,
    twin: bool,
    rerun: str,
    rerun_url: str | None,
    rerun_rate_hz: float | None = DEFAULT_HZ,
) -> Live | None:
    """The twin's process and the rerun stream (None with neither) at `rerun_rate_hz` (None:
    every sample), started now: the twin loads the model while the rig connects."""
    if rerun == "connect" and not rerun_url:
        usage("--rerun connect needs --rerun-url URL (the viewer's address)")
    # the model's first compile on this machine, announced, before anything waits on it (the
    # twin's process and the simulated plant then load it from the disk cache); every run needs
    # it: the commissioning checks' probe is judged against it (rig.run.probe). It is loaded
    # into this process while the simulated bench's process starts (connect: Rig.open's
    # `meanwhile`), not before: ~1 s of wall time at load 6 that the bench's start had anyway
    from rig.cli.model_compile import ensure_model_compiled

    ensure_model_compiled(load=False)
    if rerun == "serve":  # the address to open, said before the run starts
        from rig.live.stream_sink import resolve_sink

        uri = resolve_sink("serve", path=None, url=None, bind="127.0.0.1", port=None, env=None)
        click.echo(
            f"rerun     serving the run at {uri.target} once its session starts: "
            f"open a viewer with `rerun {uri.target}`"
        )
    if twin or rerun != "off":
        from rig.live.residuals import make_live

        live = make_live(
            checked.plan, twin=twin, rerun=rerun, url=rerun_url, rerun_rate_hz=rerun_rate_hz
        )
        mark("live_started")
        return live
    return None


def connect(
    checked: RigPlan, clock_mode: str, live: Live | None, o: RunOptions, hold: list
) -> Rig | None:
    """The connected rig, its identities printed; None if it did not connect (said on stderr,
    recorded as a failed session, what was made stopped). The rig goes into `hold` before
    anything is printed: a Ctrl-C right after "connected" must find it to put it in its safe
    state (appended after the line, a signal in between left it out: exit 130, no safe state)."""
    from drivers.core.errors import InstrumentError
    from drivers.bench.rigfile import RigFileError

    t0 = time.monotonic()
    mark("connect")
    try:
        rig = _open_rig(checked, clock_mode)
    except RigFileError as e:
        teardown(None, live)
        usage(f"rig file rejected\n{e}")
    except Exception as e:  # noqa: BLE001 - an instrument's error, or any other: one line
        teardown(None, live)
        text = str(e) if isinstance(e, InstrumentError) else f"{type(e).__name__}: {e}"
        click.echo(f"error: cannot connect the rig: {text}", err=True)
        for line in getattr(e, "rig_safe_state", ()):  # what connected, in its safe state
            click.echo(line, err="NOT CONFIRMED" in line or "FAILED" in line)
        record_connect_failure(
            checked.plan,
            checked.rig_text,
            o.out_dir,
            text,
            e.identified if isinstance(e, InstrumentError) else (),
            config=checked.config,
            # the calibrations in force and the budgets, recorded too
            allow_expired=o.allow_expired_calibration,
        )
        if o.debug and not isinstance(e, InstrumentError):
            traceback.print_exc()
        return None
    hold.append(rig)
    mark("connected")
    connect_s = time.monotonic() - t0
    click.echo(
        f"connected in {connect_s:.1f} s: "
        + ", ".join(f"{k} {v}" for k, v in safe_identities(rig).items())
    )
    for k, v in safe_identities(rig).items():  # e.g. the flow meter's poll_hz out of reach
        if "WARNING: " in v:
            click.echo(f"warning: {k}: {v.split('WARNING: ', 1)[1]}", err=True)
    if live is not None:  # the next seconds: no silence before the first step line
        what = [
            n
            for n, on in (
                ("the twin", live.twin is not None),
                ("the rerun stream", live.stream_args is not None and live.stream_args[0] != "off"),
            )
            if on
        ]
        if what:
            click.echo(f"starting  {' and '.join(what)} (a few seconds), then the first step")
    return rig


def _open_rig(checked: RigPlan, clock_mode: str) -> Rig:
    """Rig.open on the run's clock, the model loaded into this process meanwhile (from the disk
    cache start_live made sure of: while the simulated bench's process starts)."""
    import model
    from drivers.bench.rig import Rig

    return Rig.open(
        checked.rig_path,
        fast=clock_mode == "fast",
        paced=clock_mode == "paced",
        meanwhile=model.warm_up,
    )


def record_connect_failure(
    plan,
    rig_text: str,
    out_dir: str,
    reason: str,
    identified,
    config: RigConfig | None = None,
    allow_expired: bool = False,
) -> None:
    """The session of a run whose rig did not connect (status failed, the reason, what was
    opened and identified, the calibrations in force); a session that cannot be written is only
    a warning here."""
    from drivers.channels import CHANNEL_UNITS
    from rig.cli.calibration import session_attrs as flag_attrs
    from rig.run import runner as R
    from rig.run.records import calibration_attrs

    try:
        attrs = (
            {**calibration_attrs(config), **flag_attrs(allow_expired)}
            if config is not None
            else None
        )
        p = R.record_failed_connect(
            plan, rig_text, CHANNEL_UNITS, out_dir, reason, identified, attrs=attrs
        )
        click.echo(f"session   {p}  (failed: the rig did not connect)")
    except Exception as e:  # noqa: BLE001 - the connect error is the message that matters
        click.echo(
            f"warning: the failed connect could not be recorded: {type(e).__name__}: {e}", err=True
        )


def safe_identities(rig) -> dict[str, str]:
    """The rig's identities to print, the CAN nodes left out; none if they cannot be read."""
    try:
        ids = rig.identities()
    except Exception:  # noqa: BLE001
        return {}
    return {k: v for k, v in ids.items() if not k.startswith("can node")}


def teardown(rig, live) -> list[str]:
    """After a set-up interrupt: the rig's safe state and close, the twin and stream stopped."""
    errors = []
    if rig is not None:
        try:
            errors += [f"safe state: {e}" for e in rig.safe_state().errors]
        except Exception as e:  # noqa: BLE001
            errors.append(f"safe state: {type(e).__name__}: {e}")
        try:
            rig.close()
        except Exception as e:  # noqa: BLE001
            errors.append(f"rig close: {type(e).__name__}: {e}")
    if live is not None:
        try:
            live.close()
        except Exception as e:  # noqa: BLE001
            errors.append(f"live close: {type(e).__name__}: {e}")
    return errors
