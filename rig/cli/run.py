"""`rig run PROTOCOL.yaml`: run a protocol on the rig and write one session file.

The click command `run` is registered on the `rig` group by rig/cli/app.py; it also runs on its own:
`python -m rig.cli.run PROTOCOL.yaml ...`.

Exit codes: 0 completed; 1 failed (an unexpected error, or the rig could not be connected);
2 bad input (protocol, rig file, options, limits), nothing was touched; 3 aborted by a trip
(over-pressure, over-current, a silent sensor, an instrument fault); 4 completed with invalid data
(a channel whose rig-file `when_invalid` is `mark`, the flow meter's default, had no valid sample
in a step's measurement: the step is marked invalid_data); 5 completed, but the model disagrees
(a step's flow outside the twin's band, or beyond its uncertainty with `residuals.verdict.criterion:
en`, `residuals.verdict`: rig/run/verdict.py; status
completed_model_disagrees; it wins over 4); 130 interrupted (Ctrl-C or SIGTERM, at
any moment: during set-up it is cut short, during the run the runner stops at its next check;
the safe state either way); 129 the terminal hung up (SIGHUP, or the terminal found gone: the
same as 130, the session's reason "hangup"; under nohup SIGHUP is ignored and the run goes on).

Every run that passed validation leaves a session saying what happened, a failed connect
included (status failed, the reason, what was opened and identified before it failed).
"""

from __future__ import annotations

import contextlib
import math
import traceback
from pathlib import Path
from typing import TYPE_CHECKING

import click

from drivers.core.timings import mark
from rig.cli.calibration import allow_expired_option, allowed, refuse_expired
from rig.cli.calibration import session_attrs as calibration_attrs
from rig.cli.rerun_rate import rerun_rate_hz, rerun_rate_option
from rig.cli.run_setup import (
    RunOptions,
    check_out_dir,
    check_free_space,
    choose_clock,
    connect,
    print_plan,
    start_live,
    teardown,
)
from rig.cli.stopping import (
    EXIT_FAILED,
    EXIT_HANGUP,
    EXIT_INTERRUPTED,
    EXIT_INVALID_DATA,
    EXIT_MODEL_DISAGREES,
    EXIT_OK,
    EXIT_TRIP,
    EXIT_USAGE,
    SetupInterrupted,
    CommandSignals,
    exit_command,
    is_program,
    note,
    usage,
)


if TYPE_CHECKING:
    from drivers.bench.rig import Rig
    from rig.run.control import Keys
    from rig.live.residuals import Live
    from rig.protocol.load import RigPlan
    from rig.run.results import RunOutcome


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
    help="Viewer address for --rerun connect (e.g. rerun+http://127.0.0.1:9876/relay; /proxy before rerun 0.47).",
)
@click.option(
    "--twin/--no-twin",
    default=True,
    show_default=True,
    help="Run the model beside the test and record model and residuals.",
)
@click.option("--allow-long", is_flag=True, help="Accept a protocol of more than 24 h of rig time.")
@click.option("--debug", is_flag=True, help="Show the traceback of an unexpected error.")
@click.option(
    "--catalog",
    "catalog",
    metavar="URL",
    default=None,
    envvar="RIG_CATALOG",
    help="Register the session in this catalog as the run ends (rig catalog; a catalog that is "
    "down leaves it pending, registered later). [env: RIG_CATALOG; key: TILED_API_KEY]",
)
@allow_expired_option  # read where it applies (rig.cli.calibration.allowed)
@rerun_rate_option  # read where the stream is made (rerun_rate_hz(), in _run_inner)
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
    catalog: str | None = None,
    allow_expired_calibration: bool = False,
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
    the rig file's when_invalid: the flow meter by default), 5 completed but the model
    disagrees (a step's flow outside the twin's band: the protocol's residuals.verdict, else the
    rig file's twin.flow_error_band_pct, else 25 %: an operator action not done?), 130
    interrupted, 129 the terminal hung up (SIGHUP; a run meant to outlive its terminal: under
    tmux, nohup or systemd-run).
    """
    # Ctrl-C, SIGTERM and SIGHUP from here on: during set-up they cut it short
    # (SetupInterrupted), during the run they go to the runner; either way the safe state,
    # exit 130 (129: SIGHUP)
    stop = CommandSignals().install()
    click.get_current_context().meta["rig.catalog"] = catalog  # rig.cli.catalog.register_after_run
    options = RunOptions(
        protocol_file=protocol_file,
        rig_file=rig_file,
        out_dir=out_dir,
        clock_mode=clock_mode,
        fast=fast,
        yes=yes,
        rerun=rerun,
        rerun_url=rerun_url,
        rerun_rate_hz=rerun_rate_hz(),
        twin=twin,
        allow_long=allow_long,
        allow_expired_calibration=allowed(),
        debug=debug,
    )
    try:
        code = _run(stop, options)
    finally:
        _signals_after(stop)
    mark("last_line")
    exit_command(code)


def _signals_after(stop: CommandSignals) -> None:
    if is_program():  # the process ends now: a late Ctrl-C is ignored,
        stop.hand_to(lambda signum, frame: None)  # never a traceback from the exit
    else:
        stop.restore()  # (a caller invoking the command goes on)


def _run(stop: CommandSignals, o: RunOptions) -> int:
    mark("command")  # the interpreter started, the command's imports done
    hold: list = []  # [live, rig] as they are made
    # the p and r keys from the first moment: cbreak now, so that a key pressed while the rig
    # connects is neither echoed nor lost; the runner takes its keys from here
    from rig.run.control import Keys

    keys = Keys()
    keys.open()
    try:
        return _run_inner(stop, o, hold, keys if keys.enabled else None)
    except SetupInterrupted as si:
        return _setup_interrupted(stop, hold, si)
    finally:
        keys.close()  # the terminal's own mode back, however the run ended


def _setup_interrupted(stop: CommandSignals, hold: list, si: SetupInterrupted) -> int:
    """A signal during set-up: what was made is stopped, the rig (if connected) put in its safe
    state (if it was connecting: what had connected, which Rig.open says on the exception)."""
    live, rig = (hold + [None, None])[:2]
    said = getattr(si, "rig_safe_state", ())  # (it came while the rig connected)
    where = (
        "while connecting the rig"
        if rig is None and (live is not None or said)
        else "before connecting the rig"
        if rig is None
        else "before the run began"
    )
    note(
        f"\nstopping: {stop.reason} {where}; "
        + ("putting the rig in its safe state\n" if rig is not None else "nothing was run\n")
    )
    for line in said:
        click.echo(line)
    errors = teardown(rig, live)
    for e in errors:
        click.echo(f"warning: {e}", err=True)
    if rig is not None:
        click.echo(
            "safe state: generator output off, amplifier standby"
            + (" (with errors, see above)" if errors else "")
        )
    click.echo(f"aborted: {stop.reason} {where}; no session was written", err=True)
    return stop.exit_code


def _run_inner(stop: CommandSignals, o: RunOptions, hold: list, keys: Keys | None = None) -> int:
    """The command; `hold` gets [live, rig] as they are made (for the set-up interrupt); `keys`
    the terminal's key reader, open since the command started (None: no terminal)."""
    from drivers.bench.rigfile import RigFileError
    from rig.protocol import load as P

    # 1-3. the protocol, the rig file (--rig, else the protocol's, else the built-in simulated
    # rig) and every step against the limits in force: one check, the one `rig check` makes
    # (the model is compiled, announced, once everything else has passed: the stroke check
    # runs it, rig/protocol/stroke.py; a typo is refused without waiting for a compile)
    from rig.cli.model_compile import compile_if_needed

    try:
        checked = P.load_on_rig(
            o.protocol_file, o.rig_file, allow_long=o.allow_long, before_model=compile_if_needed
        )
    except P.ProtocolError as e:
        click.echo(f"error: protocol rejected\n{e}", err=True)
        return EXIT_USAGE
    except RigFileError as e:
        usage(f"rig file rejected\n{e}")
    refuse_expired(
        checked.config, o.allow_expired_calibration
    )  # a past-due calibration: exit 2, nothing touched
    mode = choose_clock(checked.config, checked.rig_path, o.clock_mode, o.fast)
    check_out_dir(o.out_dir)
    check_free_space(checked, o.out_dir, o.twin)
    print_plan(checked, mode)
    live = start_live(checked, o.twin, o.rerun, o.rerun_url, rerun_rate_hz=o.rerun_rate_hz)
    hold.append(live)

    # 4. connect
    rig = connect(checked, mode, live, o, hold)  # (it goes into hold at once)
    if rig is None:
        return EXIT_FAILED

    # 5. run (the runner owns safety and cleanup, and closes the rig)
    outcome = _run_plan(stop, hold, checked, rig, live, o, keys)
    if outcome is None:
        return EXIT_FAILED
    stop.hand_to(lambda signum, frame: None)  # the run is over: what is left is printing
    _print_paced(rig, mode)
    return _report_outcome(outcome, o.debug)


def _run_plan(
    stop: CommandSignals,
    hold: list,
    checked: RigPlan,
    rig: Rig,
    live: Live | None,
    o: RunOptions,
    keys: Keys | None = None,
) -> RunOutcome | None:
    """The runner's run of the plan on the connected rig (the signals handed to it, the rig
    closed after it); None if the runner could not be made or raised (said on stderr)."""
    from rig.run import runner as R

    try:
        runner = R.Runner(
            checked.plan,
            rig,
            out_dir=o.out_dir,
            yes=o.yes,
            live=live,
            limits=checked.limits,  # checked once, above
            keys=keys if keys is not None else False,  # no terminal: no keys read
            attrs=calibration_attrs(o.allow_expired_calibration),  # the flag, recorded
        )
    except Exception as e:  # noqa: BLE001 - set-up
        errors = teardown(rig, live)
        click.echo(f"error: {type(e).__name__}: {e}", err=True)
        for w in errors:
            click.echo(f"warning: {w}", err=True)
        if o.debug:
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
        teardown(rig, live)
        click.echo(f"error: {type(e).__name__}: {e}", err=True)
        if o.debug:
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
        _print_next_steps(outcome.path)
        from rig.cli.catalog import register_after_run

        register_after_run(outcome.path)
    return _exit_code_of(outcome, debug)


def _print_next_steps(path: Path) -> None:
    """What to do with the session: the report, the recording (where one was saved), Python."""
    click.echo(f"next      rig report {path}   (the model against the measurement, HTML)")
    rrd = path.with_suffix(".rrd")
    if rrd.is_file():
        click.echo(f"          rerun {rrd}   (the recording; with a display)")
    click.echo(f"          python: rig.session.open({str(path)!r}).summary")


def _exit_code_of(outcome: RunOutcome, debug: bool) -> int:
    """The exit code of the run's outcome, with its one line on stderr when it did not complete."""
    if outcome.status == "completed":
        return EXIT_OK
    if outcome.status == "completed_with_invalid_data":
        click.echo(f"warning: completed with invalid data: {outcome.reason}", err=True)
        return EXIT_INVALID_DATA
    if outcome.status == "completed_model_disagrees":
        click.echo(f"warning: completed, but {outcome.reason}", err=True)
        return EXIT_MODEL_DISAGREES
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
    if outcome.trip is not None:
        return EXIT_TRIP
    from rig.run.hangup import is_hangup

    return EXIT_HANGUP if is_hangup(outcome.reason) else EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover - `python -m rig.cli.run ...`
    run(prog_name="rig run")
