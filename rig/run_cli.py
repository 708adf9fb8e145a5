"""`rig run PROTOCOL.yaml`: run a protocol on the rig and write one session file.

The click command `run` is registered on the `rig` group by rig/cli.py; it also runs on its own:
`python -m rig.run_cli PROTOCOL.yaml ...`.

Exit codes: 0 completed; 1 failed (an unexpected error, or the rig could not be connected);
2 bad input (protocol, rig file, options, limits), nothing was touched; 3 aborted by a trip
(over-pressure, over-current, a silent sensor, an instrument fault); 130 interrupted (Ctrl-C).
"""
from __future__ import annotations

import time
import traceback
from pathlib import Path

import click

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_TRIP, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


def _usage(msg: str) -> "NoReturn":  # type: ignore[name-defined]  # noqa: F821
    click.echo(f"error: {msg}", err=True)
    raise SystemExit(EXIT_USAGE)


from .protocol_cli import _dur as _fmt_s  # one duration format for check and run


@click.command("run")
@click.argument("protocol_file", metavar="PROTOCOL.yaml")
@click.option("--rig", "rig_file", metavar="FILE", default=None,
              help="Rig file (default: the protocol's `rig`, else the built-in simulated rig).")
@click.option("--out", "out_dir", metavar="DIR", default="sessions", show_default=True,
              help="Directory for the session file (created if missing).")
@click.option("--fast", is_flag=True,
              help="Virtual time, as fast as the plant computes (simulated rig only).")
@click.option("--yes", "-y", is_flag=True,
              help="Answer the operator prompts on a real rig without asking.")
@click.option("--rerun", "rerun", type=click.Choice(["auto", "spawn", "save", "connect", "serve", "off"]),
              default="auto", show_default=True,
              help="Live view: spawn a viewer (needs a display), save an .rrd beside the session, "
                   "connect to a viewer at --rerun-url, serve one (127.0.0.1), or off. "
                   "auto: spawn with a display, else save.")
@click.option("--rerun-url", "rerun_url", default=None, metavar="URL",
              help="Viewer address for --rerun connect (e.g. rerun+http://127.0.0.1:9876/proxy).")
@click.option("--twin/--no-twin", default=True, show_default=True,
              help="Run the model beside the test and record model and residuals.")
@click.option("--debug", is_flag=True, help="Show the traceback of an unexpected error.")
def run(protocol_file: str, rig_file: str | None, out_dir: str, fast: bool, yes: bool,
        rerun: str, rerun_url: str | None, twin: bool, debug: bool) -> None:
    """Run PROTOCOL.yaml on the rig and write one HDF5 session file.

    The protocol is validated before any instrument is touched. The rig is brought to its safe
    state (generator output off, amplifier standby), every step is run (operator prompts, settle
    with the drive ramp at its start, measure) with the limits checked on every sample, and the rig is returned to
    its safe state. Ctrl-C stops safely (the session is kept, marked aborted).

    A protocol named without a path that is not a file here is looked up among the shipped
    protocols (`rig protocols`), so `rig run sweep_200Hz.yaml` works from any directory.

    Exit codes: 0 completed, 1 failed, 2 bad input, 3 aborted by a trip, 130 interrupted.
    """
    from drivers.rigfile import RigFileError, load_rig
    from rig import protocol as P
    from rig import runner as R

    # 1. the protocol, before anything else
    try:
        plan = P.load(protocol_file)
    except P.ProtocolError as e:
        click.echo(f"error: protocol rejected\n{e}", err=True)
        raise SystemExit(EXIT_USAGE) from None

    # 2. the rig file: --rig, else the protocol's, else the built-in simulated rig
    rig_path = Path(rig_file) if rig_file else plan.rig_file
    try:
        config, _text, path = load_rig(rig_path)
    except RigFileError as e:
        _usage(f"rig file rejected\n{e}")
    if fast and not config.simulated:
        _usage(f"--fast runs the rig on a virtual clock, which only the simulated rig has: "
               f"{path} describes real hardware (simulated: false). Run without --fast.")

    # 3. the limits in force, and every step against them, still before touching anything
    limits = R.effective_limits(plan, config)
    try:
        R.check_plan(plan, limits)
    except R.LimitsError as e:
        _usage(str(e))

    # the session file's size at most (rig/session.py) against the free space in --out
    from drivers.rigfile import CHANNEL_UNITS
    from rig import session as S
    from rig.live import CHANNEL_MAP
    twin_chans = [c for c in CHANNEL_UNITS if c in CHANNEL_MAP] if twin else []
    space = S.check_free_space(out_dir, S.estimate_session_bytes(
        plan.steps, S.default_clocks(CHANNEL_UNITS, config.can.sync_hz, config.flowmeter.poll_hz),
        model=twin_chans, residual=twin_chans, texts_bytes=64 << 10))
    if not space.ok:
        _usage(space.message)
    click.echo(f"protocol  {plan.name}  ({plan.source})  {len(plan.steps)} steps, "
               f"{_fmt_s(plan.total_s)} of rig time")
    click.echo(f"rig       {config.name}  ({path}){'  --fast: virtual time' if fast else ''}")
    click.echo("limits in force (the stricter of protocol and rig):")
    for line in limits.describe():
        click.echo(line)

    if rerun == "connect" and not rerun_url:
        _usage("--rerun connect needs --rerun-url URL (the viewer's address)")
    # the twin's process starts now: it loads the model while the rig connects
    live = None
    if twin or rerun != "off":
        from rig.live import make_live
        live = make_live(plan, twin=twin, rerun=rerun, url=rerun_url)

    # 4. connect
    from drivers.errors import InstrumentError
    from drivers.rig import Rig
    t0 = time.monotonic()
    rig = None
    try:
        rig = Rig.open(rig_path, fast=fast)
    except RigFileError as e:
        _usage(f"rig file rejected\n{e}")
    except InstrumentError as e:
        click.echo(f"error: cannot connect the rig: {e}", err=True)
        raise SystemExit(EXIT_FAILED) from None
    except KeyboardInterrupt:
        click.echo("interrupted while connecting; nothing was run", err=True)
        raise SystemExit(EXIT_INTERRUPTED) from None
    except Exception as e:  # noqa: BLE001
        click.echo(f"error: cannot connect the rig: {type(e).__name__}: {e}", err=True)
        if debug:
            traceback.print_exc()
        raise SystemExit(EXIT_FAILED) from None
    connect_s = time.monotonic() - t0
    click.echo(f"connected in {connect_s:.1f} s: " + ", ".join(
        f"{k} {v}" for k, v in _safe_identities(rig).items()))

    # 5. run (the runner owns safety and cleanup, and closes the rig)
    try:
        outcome = R.Runner(plan, rig, out_dir=out_dir, yes=yes, live=live).run()
    except Exception as e:  # noqa: BLE001 - the runner returns its failures; this is set-up
        try:
            rig.safe_state()
        except Exception:  # noqa: BLE001
            pass
        click.echo(f"error: {type(e).__name__}: {e}", err=True)
        if debug:
            traceback.print_exc()
        raise SystemExit(EXIT_FAILED) from None
    finally:
        try:
            rig.close()
        except Exception:  # noqa: BLE001 - close never raises; be sure
            pass

    for e in outcome.safe_state_errors:
        click.echo(f"warning: safe state: {e}", err=True)
    for e in outcome.cleanup_errors:
        click.echo(f"warning: cleanup: {e}", err=True)
    click.echo("safe state: generator output off, amplifier standby"
               + (" (with errors, see above)" if outcome.safe_state_errors else ""))
    if outcome.path is not None:
        click.echo(f"session   {outcome.path}  ({outcome.status}, {outcome.steps_done}/"
                   f"{outcome.n_steps} steps)")
        click.echo(f"look at it: rig sessions {outcome.path.parent}   or in Python: "
                   f"rig.session.open({str(outcome.path)!r}).summary")
    if outcome.status == "completed":
        raise SystemExit(EXIT_OK)
    if outcome.status == "failed":
        click.echo(f"error: run failed: {outcome.reason}", err=True)
        if debug and outcome.traceback:
            click.echo(outcome.traceback, err=True)
        elif outcome.traceback:
            click.echo("(run with --debug for the traceback)", err=True)
        raise SystemExit(EXIT_FAILED)
    click.echo(f"aborted: {outcome.reason}", err=True)
    raise SystemExit(EXIT_TRIP if outcome.trip is not None else EXIT_INTERRUPTED)


def _safe_identities(rig) -> dict[str, str]:
    try:
        ids = rig.identities()
    except Exception:  # noqa: BLE001
        return {}
    return {k: v for k, v in ids.items() if not k.startswith("can node")}


if __name__ == "__main__":  # pragma: no cover - `python -m rig.run_cli ...`
    run(prog_name="rig run")
