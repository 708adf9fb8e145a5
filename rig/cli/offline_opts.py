"""The options the offline commands share (`rig report`, `rig fit`, `rig trend`): where their model
runs go (--scheduler, --workers) and how closely they are integrated (--rtol, --max-evals), defined
once; and the executor they run on (`open_executor`)."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING, TypeVar

import click

if TYPE_CHECKING:
    from rig.offline.executor import Executor

F = TypeVar("F", bound=Callable[..., object])


def executor_options(f: F) -> F:
    """--scheduler ADDRESS and --workers N."""
    f = click.option(
        "--workers",
        type=click.IntRange(min=1),
        default=None,
        help="Local worker processes (default: all cores; 1 = in this process).",
    )(f)
    return click.option(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Run the model on a Dask cluster (e.g. tcp://10.0.0.5:8786) instead of local "
        "processes; the results are the same.",
    )(f)


def fit_options(what: str) -> Callable[[F], F]:
    """--rtol and --max-evals of a command's fits; `what` says what one evaluation runs."""

    def add(f: F) -> F:
        f = click.option(
            "--max-evals",
            type=click.IntRange(min=1),
            default=40,
            show_default=True,
            help=f"Most residual evaluations of {what}.",
        )(f)
        return click.option(
            "--rtol",
            type=click.FloatRange(1e-8, 1e-2),
            default=1e-4,
            show_default=True,
            help="Integrator relative tolerance of the model runs.",
        )(f)

    return add


@contextmanager
def open_executor(scheduler: str | None, workers: int | None) -> Iterator[Executor]:
    """The executor of --scheduler / --workers; local workers load the compiled model from the
    cache, so it is compiled first (once, said on stderr) if it is not there yet."""
    from rig.offline.executor import Executor

    if scheduler is None:
        from rig.cli.model_compile import ensure_model_compiled

        ensure_model_compiled()
    with Executor(scheduler=scheduler, workers=workers) as ex:
        yield ex
