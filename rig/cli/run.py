"""`rig run PROTOCOL.yaml`: run a protocol on the rig and write one session file.

The click command `run` is registered on the `rig` group by rig/cli/app.py; it also runs on its own:
`python -m rig.cli.run PROTOCOL.yaml ...`.

Exit codes: 0 completed; 1 failed (an unexpected error, or the rig could not be connected);
2 bad input (protocol, rig file, options, limits), nothing was touched; 3 aborted by a trip
(over-pressure, over-current, a silent sensor, an instrument fault); 4 completed with invalid data
(a channel whose rig-file `when_invalid` is `mark`, the flow meter's default, had no valid sample
in a step's measurement: the step is marked invalid_data); 130 interrupted (Ctrl-C or SIGTERM, at
any moment: during set-up it is cut short, during the run the runner stops at its next check;
the safe state either way).

Every run that passed validation leaves a session saying what happened, a failed connect
included (status failed, the reason, what was opened and identified before it failed).
"""

from __future__ import annotations

import atexit
import contextlib
import math
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, NoReturn

import click

from rig.cli.protocols import _dur as _fmt_s  # one duration format for check and run

if TYPE_CHECKING:
    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import RigConfig
    from rig.live.residuals import Live
    from rig.run.protocol import RigPlan
    from rig.run.runner import RunOutcome

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_TRIP, EXIT_INVALID_DATA, EXIT_INTERRUPTED = (
    0,
    1,
    2,
    3,
    4,
    130,
)
EXIT_GUARD_S = 4.0  # the interpreter's exit after the last line, at most (then os._exit)


class SetupInterrupted(BaseException):
    """Ctrl-C or SIGTERM while the command sets up (before the runner owns the signals): raised
    in the main thread by `StopSignals`, whatever it was waiting on. A BaseException, so that
    no `except Exception` on the way swallows it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _note(text: str) -> None:
    try:
        os.write(2, text.encode())
    except OSError:
        pass


class StopSignals:
    """SIGINT and SIGTERM from the command's first line to its last, the same for both.

    Until `hand_to(handler)`, the first signal raises SetupInterrupted (connecting, compiling
    the model, starting the twin: every wait is cut short) and later ones are only noted, so
    the clean-up after it cannot be cut short. After `hand_to`, every signal goes to the handler
    (the runner's: it raises a flag the run acts on, and the cleanup always runs)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.signum = 0  # the first signal, 0 if none came
        self.count = 0
        self._target: Callable[[int, FrameType | None], None] | None = None
        self._old: dict[int, object] = {}

    def install(self) -> "StopSignals":
        for sig in self.SIGNALS:
            try:
                self._old[sig] = signal.signal(sig, self)
            except (ValueError, OSError):  # not the main thread (an embedding caller)
                pass
        return self

    def restore(self) -> None:
        for sig, h in self._old.items():
            try:
                signal.signal(sig, h)  # type: ignore[arg-type]
            except (ValueError, OSError, TypeError):
                pass
        self._old.clear()

    def hand_to(self, target: Callable[[int, FrameType | None], None] | None) -> None:
        self._target = target

    @property
    def reason(self) -> str:
        return (
            "interrupted by operator"
            if self.signum in (0, signal.SIGINT)
            else f"terminated ({signal.Signals(self.signum).name})"
        )

    def __call__(self, signum: int, frame: FrameType | None) -> None:
        self.count += 1
        if self._target is not None:
            self._target(signum, frame)
            return
        if self.count == 1:
            self.signum = signum
            raise SetupInterrupted(signum)
        _note("\nstill stopping: the safe state and the cleanup always run\n")


_exit_code: int | None = None


def _is_program() -> bool:
    """This process is `rig` itself (not a test runner invoking the command)."""
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path()
    return argv0.name == "rig" or Path(__file__).resolve().parents[1] in argv0.resolve().parents


def _arm_exit_guard() -> None:
    from drivers.core.children import exit_guard

    exit_guard(_exit_code if _exit_code is not None else EXIT_FAILED, EXIT_GUARD_S)


def _exit(code: int) -> NoReturn:
    """The command's end: the interpreter's exit (atexit hooks, joins) gets EXIT_GUARD_S, then
    the process ends with this code regardless."""
    global _exit_code
    if _exit_code is None and _is_program():
        atexit.register(_arm_exit_guard)  # runs first of the exit hooks (last registered)
    _exit_code = code
    raise SystemExit(code)


def _usage(msg: str) -> NoReturn:
    click.echo(f"error: {msg}", err=True)
    raise SystemExit(EXIT_USAGE)


@click.command("run")
@click.argument("protocol_file", metavar="PROTOCOL.yaml")
@click.option(
    "--rig",
    "rig_file",
    metavar="FILE",
    default=None,
    help="Rig file (default: the protocol's `rig`, else the built-in simulated rig).",
)
@click.option(
    "--out",
    "out_dir",
    metavar="DIR",
    default="sessions",
    show_default=True,
    help="Directory for the session file (created if missing).",
)
@click.option(
    "--clock",
    "clock_mode",
    type=click.Choice(["paced", "wall", "fast"]),
    default=None,
    help="Simulated rig only. paced: virtual time never ahead of real time (slower, and "
    "said so, on a busy machine; no sample lost); wall: true real time, the "
    "simulated instruments in their own process; fast: virtual time as fast as the "
    "plant computes. Default: the rig file's simulation.clock (paced).",
)
@click.option("--fast", is_flag=True, help="Same as --clock fast.")
@click.option(
    "--yes", "-y", is_flag=True, help="Answer the operator prompts on a real rig without asking."
)
@click.option(
    "--rerun",
    "rerun",
    type=click.Choice(["auto", "spawn", "save", "connect", "serve", "off"]),
    default="auto",
    show_default=True,
    help="Live view: spawn a viewer (needs a display), save an .rrd beside the session, "
    "connect to a viewer at --rerun-url, serve one (127.0.0.1), or off. "
    "auto: spawn with a display, else save.",
)
@click.option(
    "--rerun-url",
    "rerun_url",
    default=None,
    metavar="URL",
    help="Viewer address for --rerun connect (e.g. rerun+http://127.0.0.1:9876/proxy).",
)
@click.option(
    "--twin/--no-twin",
    default=True,
    show_default=True,
    help="Run the model beside the test and record model and residuals.",
)
@click.option("--allow-long", is_flag=True, help="Accept a protocol of more than 24 h of rig time.")
@click.option("--debug", is_flag=True, help="Show the traceback of an unexpected error.")
def run(
    protocol_file: str,
    rig_file: str | None,
    out_dir: str,
    clock_mode: str | None,
    fast: bool,
    yes: bool,
    rerun: str,
    rerun_url: str | None,
    twin: bool,
    allow_long: bool,
    debug: bool,
) -> None:
    """Run PROTOCOL.yaml on the rig and write one HDF5 session file.

    The protocol is validated before any instrument is touched. The rig is brought to its safe
    state (generator output off, amplifier standby), every step is run (operator prompts, settle
    with the drive ramp at its start, measure) with the limits checked on every sample, and the rig is returned to
    its safe state. Ctrl-C or SIGTERM stops safely at any moment (the session is kept, marked
    aborted; during set-up nothing is run).

    A protocol named without a path that is not a file here is looked up among the shipped
    protocols (`rig protocols`), so `rig run sweep_200Hz.yaml` works from any directory.

    Exit codes: 0 completed, 1 failed, 2 bad input, 3 aborted by a trip, 4 completed with
    invalid data (a step's measurement had no valid sample of a channel marked, not tripped, by
    the rig file's when_invalid: the flow meter by default), 130 interrupted.
    """
    # Ctrl-C and SIGTERM from here on: during set-up they cut it short (SetupInterrupted),
    # during the run they go to the runner; either way the safe state, exit 130
    stop = StopSignals().install()
    try:
        code = _run(
            stop,
            protocol_file,
            rig_file,
            out_dir,
            clock_mode,
            fast,
            yes,
            rerun,
            rerun_url,
            twin,
            allow_long,
            debug,
        )
    finally:
        if _is_program():  # the process ends now: a late Ctrl-C is ignored,
            stop.hand_to(lambda signum, frame: None)  # never a traceback from the exit
        else:
            stop.restore()  # (a caller invoking the command goes on)
    _exit(code)


def _run(
    stop: StopSignals,
    protocol_file: str,
    rig_file: str | None,
    out_dir: str,
    clock_mode: str | None,
    fast: bool,
    yes: bool,
    rerun: str,
    rerun_url: str | None,
    twin: bool,
    allow_long: bool,
    debug: bool,
) -> int:
    hold: list = []  # [live, rig] as they are made
    try:
        return _run_inner(
            stop,
            protocol_file,
            rig_file,
            out_dir,
            clock_mode,
            fast,
            yes,
            rerun,
            rerun_url,
            twin,
            allow_long,
            debug,
            hold,
        )
    except SetupInterrupted:
        # during set-up: what was made is stopped, the rig (if connected) put in its safe state
        live, rig = (hold + [None, None])[:2]
        where = (
            "while connecting the rig"
            if rig is None and live is not None
            else "before connecting the rig"
            if rig is None
            else "before the run began"
        )
        _note(
            f"\nstopping: {stop.reason} {where}; "
            + ("putting the rig in its safe state\n" if rig is not None else "nothing was run\n")
        )
        errors = _teardown(rig, live)
        for e in errors:
            click.echo(f"warning: {e}", err=True)
        if rig is not None:
            click.echo(
                "safe state: generator output off, amplifier standby"
                + (" (with errors, see above)" if errors else "")
            )
        click.echo(f"aborted: {stop.reason} {where}; no session was written", err=True)
        return EXIT_INTERRUPTED


def _teardown(rig, live) -> list[str]:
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


def _run_inner(
    stop: StopSignals,
    protocol_file: str,
    rig_file: str | None,
    out_dir: str,
    clock_mode: str | None,
    fast: bool,
    yes: bool,
    rerun: str,
    rerun_url: str | None,
    twin: bool,
    allow_long: bool,
    debug: bool,
    hold: list,
) -> int:
    """The command; `hold` gets [live, rig] as they are made (for the set-up interrupt)."""
    from drivers.bench.rigfile import RigFileError
    from rig.run import protocol as P

    # 1-3. the protocol, the rig file (--rig, else the protocol's, else the built-in simulated
    # rig) and every step against the limits in force: one check, the one `rig check` makes
    try:
        checked = P.load_on_rig(protocol_file, rig_file, allow_long=allow_long)
    except P.ProtocolError as e:
        click.echo(f"error: protocol rejected\n{e}", err=True)
        return EXIT_USAGE
    except RigFileError as e:
        _usage(f"rig file rejected\n{e}")
    mode = _clock_mode(checked.config, checked.rig_path, clock_mode, fast)
    _check_free_space(checked, out_dir, twin)
    _print_plan(checked, mode)
    live = _start_live(checked, twin, rerun, rerun_url)
    hold.append(live)

    # 4. connect
    rig = _connect(checked, mode, live, out_dir, debug)
    if rig is None:
        return EXIT_FAILED
    hold.append(rig)

    # 5. run (the runner owns safety and cleanup, and closes the rig)
    outcome = _run_plan(stop, hold, checked, rig, live, out_dir, yes, debug)
    if outcome is None:
        return EXIT_FAILED
    stop.hand_to(lambda signum, frame: None)  # the run is over: what is left is printing
    _print_paced(rig, mode)
    return _report_outcome(outcome, debug)


def _clock_mode(config: RigConfig, path: Path, clock_mode: str | None, fast: bool) -> str:
    """The clock the run takes (fast, paced or wall) from --clock, --fast and the rig file; a
    usage error where they contradict each other or ask a virtual clock of real hardware."""
    if fast:
        if clock_mode not in (None, "fast"):
            _usage(f"--fast and --clock {clock_mode} contradict each other")
        clock_mode = "fast"
    if clock_mode in ("fast", "paced") and not config.simulated:
        opt = "--fast" if fast else f"--clock {clock_mode}"
        _usage(
            f"{opt} runs the rig on a virtual clock, which only the simulated rig has: "
            f"{path} describes real hardware (simulated: false). Run without {opt}."
        )
    if clock_mode is None:
        clock_mode = config.simulation.clock if config.simulated and config.simulation else "wall"
    return clock_mode


def _check_free_space(checked: RigPlan, out_dir: str, twin: bool) -> None:
    """The session file's size at most (rig/session/space.py) against the free space in --out:
    a usage error if it may not fit."""
    from drivers.bench.rigfile import CHANNEL_UNITS
    from rig import session as S
    from rig.live.residuals import CHANNEL_MAP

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
        _usage(space.message)


def _print_plan(checked: RigPlan, clock_mode: str) -> None:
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


def _start_live(checked: RigPlan, twin: bool, rerun: str, rerun_url: str | None) -> Live | None:
    """The twin's process and the rerun stream (None with neither), started now: the twin loads
    the model while the rig connects."""
    if rerun == "connect" and not rerun_url:
        _usage("--rerun connect needs --rerun-url URL (the viewer's address)")
    # the model's first compile on this machine, announced, before anything waits on it (the
    # twin's process and the simulated plant then load it from the disk cache)
    if twin or checked.config.simulated:
        from rig.cli.model import ensure_model_compiled

        ensure_model_compiled()
    if twin or rerun != "off":
        from rig.live.residuals import make_live

        return make_live(checked.plan, twin=twin, rerun=rerun, url=rerun_url)
    return None


def _connect(
    checked: RigPlan, clock_mode: str, live: Live | None, out_dir: str, debug: bool
) -> Rig | None:
    """The connected rig, its identities printed; None if it did not connect (said on stderr,
    recorded as a failed session, what was made stopped)."""
    from drivers.core.errors import InstrumentError
    from drivers.bench.rig import Rig
    from drivers.bench.rigfile import RigFileError

    t0 = time.monotonic()
    try:
        rig = Rig.open(checked.rig_path, fast=clock_mode == "fast", paced=clock_mode == "paced")
    except RigFileError as e:
        _teardown(None, live)
        _usage(f"rig file rejected\n{e}")
    except Exception as e:  # noqa: BLE001 - an instrument's error, or any other: one line
        _teardown(None, live)
        text = str(e) if isinstance(e, InstrumentError) else f"{type(e).__name__}: {e}"
        click.echo(f"error: cannot connect the rig: {text}", err=True)
        _record_failed_connect(
            checked.plan,
            checked.rig_text,
            out_dir,
            text,
            e.identified if isinstance(e, InstrumentError) else (),
        )
        if debug and not isinstance(e, InstrumentError):
            traceback.print_exc()
        return None
    connect_s = time.monotonic() - t0
    click.echo(
        f"connected in {connect_s:.1f} s: "
        + ", ".join(f"{k} {v}" for k, v in _safe_identities(rig).items())
    )
    return rig


def _run_plan(
    stop: StopSignals,
    hold: list,
    checked: RigPlan,
    rig: Rig,
    live: Live | None,
    out_dir: str,
    yes: bool,
    debug: bool,
) -> RunOutcome | None:
    """The runner's run of the plan on the connected rig (the signals handed to it, the rig
    closed after it); None if the runner could not be made or raised (said on stderr)."""
    from rig.run import runner as R

    try:
        runner = R.Runner(
            checked.plan, rig, out_dir=out_dir, yes=yes, live=live, limits=checked.limits
        )  # the limits checked once, above
    except Exception as e:  # noqa: BLE001 - set-up
        errors = _teardown(rig, live)
        click.echo(f"error: {type(e).__name__}: {e}", err=True)
        for w in errors:
            click.echo(f"warning: {w}", err=True)
        if debug:
            traceback.print_exc()
        return None
    # from here on a signal goes to the runner (it only raises a flag: the run stops at its
    # next check, the safe state and the cleanup always run); so it does before run() has
    # installed the runner's own handlers, and after it has put these back
    stop.hand_to(runner._on_signal)  # noqa: SLF001 - the runner's handler (no public name yet)
    hold.clear()  # the runner closes them
    try:
        return runner.run()
    except Exception as e:  # noqa: BLE001 - the runner returns its failures; be sure
        _teardown(rig, live)
        click.echo(f"error: {type(e).__name__}: {e}", err=True)
        if debug:
            traceback.print_exc()
        return None
    finally:
        with contextlib.suppress(Exception):  # close never raises; be sure
            rig.close()


def _print_paced(rig: Rig, clock_mode: str) -> None:
    """On the paced clock: whether the simulation kept real time."""
    rtf = rig.clock.realtime_factor() if clock_mode == "paced" else None
    if rtf is not None and math.isfinite(rtf):
        if rtf >= 0.97:
            click.echo(f"clock     paced: the simulation kept real time ({rtf:.2f}x)")
        else:
            click.echo(
                f"clock     paced: this machine could not keep real time: the simulation ran "
                f"at {rtf:.2f}x real time (slower, no sample lost)"
            )


def _report_outcome(outcome: RunOutcome, debug: bool) -> int:
    """The safe state, the session and the end of the run, printed; the exit code."""
    for msg in outcome.safe_state_errors:
        click.echo(f"warning: safe state: {msg}", err=True)
    for msg in outcome.cleanup_errors:
        click.echo(f"warning: cleanup: {msg}", err=True)
    if outcome.by_hand:
        click.echo("SAFE STATE NOT CONFIRMED. Do this by hand now:", err=True)
        for action in outcome.by_hand:
            click.echo(f"  - {action}", err=True)
    else:
        click.echo(
            "safe state: generator output off, amplifier standby"
            + (" (with errors, see above)" if outcome.safe_state_errors else "")
        )
    if outcome.path is not None:
        click.echo(
            f"session   {outcome.path}  ({outcome.status}, {outcome.steps_done}/"
            f"{outcome.n_steps} steps)"
        )
        click.echo(
            f"look at it: rig sessions {outcome.path.parent}   or in Python: "
            f"rig.session.open({str(outcome.path)!r}).summary"
        )
    return _exit_code_of(outcome, debug)


def _exit_code_of(outcome: RunOutcome, debug: bool) -> int:
    """The exit code of the run's outcome, with its one line on stderr when it did not complete."""
    if outcome.status == "completed":
        return EXIT_OK
    if outcome.status == "completed_with_invalid_data":
        click.echo(f"warning: completed with invalid data: {outcome.reason}", err=True)
        return EXIT_INVALID_DATA
    from rig.session import SessionDiskFull

    if outcome.status == "failed" and isinstance(outcome.error, SessionDiskFull):
        click.echo(f"error: {outcome.error}", err=True)  # one line: the file is valid so far
        return EXIT_FAILED
    if outcome.status == "failed":
        click.echo(f"error: run failed: {outcome.reason}", err=True)
        if debug and outcome.traceback:
            click.echo(outcome.traceback, err=True)
        elif outcome.traceback:
            click.echo("(run with --debug for the traceback)", err=True)
        return EXIT_FAILED
    click.echo(f"aborted: {outcome.reason}", err=True)
    return EXIT_TRIP if outcome.trip is not None else EXIT_INTERRUPTED


def _record_failed_connect(plan, rig_text: str, out_dir: str, reason: str, identified) -> None:
    """The session of a run whose rig did not connect (status failed, the reason, what was
    opened and identified); a session that cannot be written is only a warning here."""
    from drivers.bench.rigfile import CHANNEL_UNITS
    from rig.run import runner as R

    try:
        p = R.record_failed_connect(plan, rig_text, CHANNEL_UNITS, out_dir, reason, identified)
        click.echo(f"session   {p}  (failed: the rig did not connect)")
    except Exception as e:  # noqa: BLE001 - the connect error is the message that matters
        click.echo(
            f"warning: the failed connect could not be recorded: {type(e).__name__}: {e}", err=True
        )


def _safe_identities(rig) -> dict[str, str]:
    try:
        ids = rig.identities()
    except Exception:  # noqa: BLE001
        return {}
    return {k: v for k, v in ids.items() if not k.startswith("can node")}


if __name__ == "__main__":  # pragma: no cover - `python -m rig.cli.run ...`
    run(prog_name="rig run")
