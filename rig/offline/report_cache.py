"""The report's model-run cache: an operating point (`rig.offline.executor.Job`) is a pure function of
its inputs, so its result is kept on disk under a digest of everything it depends on and reused by
the next report that needs the same run (the same session reported again, or another session of
the same protocol with the same parameters).

The key: SHA-256 over the job's repr (parameters, conditions, ablations, tolerance, timing; floats
as their exact repr), the contents of the `model` package's source files, and the Python, numpy
and numba versions. A change to any of them is a new key, never a stale hit. Waveform jobs
(sessions without the live twin) are not cached: they are few and large.

Where, and how (rig.session.model_runs, whose store the stroke plan and U_model share):
$RIG_MODEL_CACHE (a directory; `off` turns the cache off), else $XDG_CACHE_HOME/meha-rig/model-runs,
else ~/.cache/meha-rig/model-runs. One JSON file per run, written atomically; an unreadable or
unwritable entry is a miss, never an error.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rig.offline.executor import Job, WaveJob
from rig.session import model_runs
from rig.session.model_runs import cache_dir


def task_key(task: Job) -> str:
    """The run's key in the store (rig.session.model_runs): its repr with the model's digest."""
    return model_runs.run_key(repr(task))


@dataclass
class ModelCache:
    """Operating-point results on disk, by `task_key` (rig.session.model_runs' store)."""

    root: Path

    def get(self, task: Job) -> dict[str, Any] | None:
        return model_runs.get(task_key(task), self.root)

    def put(self, task: Job, result: dict[str, Any]) -> None:
        model_runs.put(task_key(task), result, self.root)  # unwritable: the report all the same


def open_cache(enabled: bool = True) -> ModelCache | None:
    d = cache_dir() if enabled else None
    return ModelCache(d) if d is not None else None


def lookup(
    cache: ModelCache | None, tasks: Sequence[Job | WaveJob]
) -> tuple[list[dict[str, Any] | None], list[int]]:
    """(results found, None where not; the indices of the tasks still to run)."""
    found: list[dict[str, Any] | None] = [
        cache.get(t) if cache is not None and isinstance(t, Job) else None for t in tasks
    ]
    return found, [i for i, r in enumerate(found) if r is None]


def cached_map(
    run: Callable[[list[Job | WaveJob]], list[dict[str, Any]]],
    cache: ModelCache | None,
    tasks: Sequence[Job | WaveJob],
    found: list[dict[str, Any] | None] | None = None,
) -> tuple[list[dict[str, Any]], int]:
    """Every task's result, in order: from the cache where there (or `found`, a `lookup` made
    before), else from `run(the missing tasks)` (then stored). -> (results, how many came from
    the cache)."""
    if found is None:
        found, _ = lookup(cache, tasks)
    todo = [i for i, r in enumerate(found) if r is None]
    fresh = run([tasks[i] for i in todo]) if todo else []
    return fill(cache, tasks, found, todo, fresh), len(tasks) - len(todo)


def fill(
    cache: ModelCache | None,
    tasks: Sequence[Job | WaveJob],
    found: Sequence[dict[str, Any] | None],
    todo: Sequence[int],
    fresh: Sequence[dict[str, Any]],
) -> list[dict[str, Any]]:
    """Every task's result, in order: `found` (a `lookup`) with the runs of the tasks `todo`
    (`fresh`, in their order) put in, and stored in the cache."""
    got = list(found)
    for i, r in zip(todo, fresh):
        got[i] = r
        t = tasks[i]
        if cache is not None and isinstance(t, Job):
            cache.put(t, r)
    out = [r for r in got if r is not None]
    if len(out) != len(tasks):
        raise RuntimeError("a model run returned no result (a bug)")
    return out
