"""The report's model-run cache (rig/offline/report_cache.py): a hit returns what the run returned,
bit for bit; anything the result depends on changes the key; a damaged entry is a miss; waveform
jobs are never cached; `off` turns it off."""

from __future__ import annotations

import dataclasses
import json

import pytest

from model import Conditions, load_params
from rig.offline import report_cache as C
from rig.offline.executor import Job, WaveJob, run_task
from rig.session import model_runs as R

COND = Conditions(frequency_hz=200.0, vpp_v=6.0, bias_v=3.0, accumulator_pa=0.4e6, load_kg=8.0)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv(R.CACHE_ENV, str(tmp_path / "runs"))
    c = C.open_cache()
    assert c is not None and c.root == tmp_path / "runs"
    return c


def _counting_run():
    calls: list[list] = []

    def run(tasks):
        calls.append(list(tasks))
        return [run_task(t) for t in tasks]

    return run, calls


def test_a_hit_is_the_run_itself(cache):
    p = load_params()
    tasks = [Job(p, COND), Job(p, COND, ("eddy",))]
    run, calls = _counting_run()
    first, hits = C.cached_map(run, cache, tasks)
    assert hits == 0 and len(calls) == 1 and len(calls[0]) == 2
    again, hits = C.cached_map(run, cache, tasks)
    assert hits == 2 and len(calls) == 1  # nothing run the second time
    assert again == first  # floats through JSON keep every bit (repr round trip)
    assert json.dumps(again) == json.dumps(first)


def test_what_the_result_depends_on_is_in_the_key(cache, monkeypatch):
    p = load_params()
    base = Job(p, COND)
    others = [
        Job(dataclasses.replace(p, k_R=p.k_R * (1 + 1e-12)), COND),
        Job(p, dataclasses.replace(COND, load_kg=8.000000001)),
        Job(p, COND, ("inertance",)),
        Job(p, COND, rtol=1e-4),
        Job(p, COND, settle_s=0.2),
    ]
    keys = {C.task_key(j) for j in [base, *others]}
    assert len(keys) == 1 + len(others)
    k0 = C.task_key(base)
    monkeypatch.setattr(R, "model_digest", lambda: "another model")
    assert C.task_key(base) != k0  # a changed model source is a new key


def test_a_damaged_entry_is_a_miss_and_is_rewritten(cache):
    job = Job(load_params(), COND)
    cache.put(job, {"flow_lpm": 1.0})
    path = R.path(C.task_key(job), cache.root)
    path.write_text('{"flow_lpm": ')  # cut short
    assert cache.get(job) is None
    run, calls = _counting_run()
    out, hits = C.cached_map(run, cache, [job])
    assert hits == 0 and len(calls) == 1
    assert cache.get(job) == out[0]


def test_waveform_jobs_always_run(cache):
    wave = WaveJob(params=load_params(), conditions=COND, t0_s=0.0, t1_s=0.002)
    found, todo = C.lookup(cache, [wave])
    assert found == [None] and todo == [0]
    calls = []
    C.cached_map(lambda ts: calls.append(ts) or [{"t_s": [0.0]}], cache, [wave])
    C.cached_map(lambda ts: calls.append(ts) or [{"t_s": [0.0]}], cache, [wave])
    assert len(calls) == 2
    assert not list(cache.root.rglob("*.json"))


def test_off_and_default_places(monkeypatch, tmp_path):
    monkeypatch.setenv(R.CACHE_ENV, "off")
    assert R.cache_dir() is None and C.open_cache() is None
    monkeypatch.delenv(R.CACHE_ENV)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert R.cache_dir() == tmp_path / "meha-rig" / "model-runs"
    assert C.open_cache(enabled=False) is None


def test_an_unwritable_cache_still_gives_results(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    cache = C.ModelCache(blocker / "runs")
    run, calls = _counting_run()
    out, hits = C.cached_map(run, cache, [Job(load_params(), COND)])
    assert hits == 0 and len(out) == 1 and "flow_lpm" in out[0]
