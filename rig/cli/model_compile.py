"""The model's kernel compiled before a command waits on it.

`ensure_model_compiled()` is for every command that is about to run the model (`rig model`, and the
rig's commands before they start the simulated rig or the twin): on a machine where the model's
kernel is not compiled yet it says so on stderr before anything waits on it, then compiles it once
(the numba disk cache keeps it for later runs and for the rig's other processes).
"""

from __future__ import annotations

import sys
from typing import Callable

import click

__all__ = ["ensure_model_compiled"]


def ensure_model_compiled(
    echo: Callable[[str], None] | None = None, *, load: bool = True
) -> float | None:
    """Compile the model's kernel now if it is not compiled (or cached on disk) yet, announcing it
    on stderr (`echo`: where the lines go instead), and load it into this process (unless `load`
    is False: its caller loads it later, with `model.warm_up()`). Returns the compile's wall
    seconds, or None if there was nothing to compile (loaded: about a second at load 6).

    The compile runs in a child process that writes the disk cache (this process then loads it):
    a Ctrl-C or SIGTERM meanwhile ends the child at once and leaves no half-compiled numba state
    in this process (interrupted in-process, numba was left with 'no compiled object yet' and
    the command ended with a traceback); the child ignores Ctrl-C and dies with this process."""
    import subprocess
    import time

    import model

    say = echo or (lambda line: click.echo(line, err=True))
    if model.is_compiled():
        if load:
            model.warm_up()  # load it now rather than at the first step
        return None
    say(f"compiling the model (first run on this machine, ~{model.COLD_COMPILE_S:.0f} s)...")
    t0 = time.monotonic()
    live = echo is None and sys.stderr.isatty()
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"from rig.cli.model_compile import _compile_child; _compile_child({live!r})",
        ],
        preexec_fn=_child_preexec,
    )
    try:
        rc = proc.wait()
    except BaseException:
        proc.kill()
        proc.wait()
        raise
    if rc != 0:  # compile here instead, to show what is wrong
        say(f"  (the compiling process ended with code {rc}: compiling here)")
    if load or rc != 0:
        model.warm_up()  # from the cache the child wrote
    elapsed = time.monotonic() - t0
    where = model.compile_status().cache_dir
    say(f"model compiled in {elapsed:.1f} s" + (f" (cached in {where})" if where else ""))
    return elapsed


def compile_if_needed() -> None:
    """Compile the model (announced) only if it is not compiled yet, without loading it: what
    `rig check` and `rig run` pass to load_on_rig as `before_model` (the stroke check then
    loads what it needs)."""
    import model

    if not model.is_compiled():
        ensure_model_compiled()


def _child_preexec() -> None:
    """In the compiling child before exec: ignore Ctrl-C (the parent owns it) and die with the
    parent (Linux PR_SET_PDEATHSIG)."""
    import signal

    from drivers.core.children import set_parent_death_signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    set_parent_death_signal(signal.SIGKILL)


def _compile_child(live: bool) -> None:
    """The compiling child: warm_up (numba writes the disk cache), progress on a terminal."""
    import model

    def show(p: "model.Progress") -> None:  # on a terminal: what it is compiling now
        if live and not p.done:
            click.echo(
                f"\r\033[K  {p.index}/{p.total} {p.name} (at {p.elapsed_s:.1f} s)",
                err=True,
                nl=False,
            )

    model.warm_up(show)
    if live:
        click.echo("\r\033[K", err=True, nl=False)
