"""Model runs kept on disk (rig/session/model_runs.py): the key, the store, and its two users
below the report (the stroke plan's expected flow, each step's U_model)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from model.params import ParameterSet
from rig.protocol import stroke
from rig.protocol.plan import Setpoints
from rig.run.model_u import CHANNELS, ModelU
from rig.session import model_runs as R


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    d = tmp_path / "runs"
    monkeypatch.setenv(R.CACHE_ENV, str(d))
    return d


def test_the_key_follows_the_description_and_the_callers_source(tmp_path: Path) -> None:
    src = tmp_path / "caller.py"
    src.write_text("x = 1\n")
    k = R.run_key("a run", src)
    assert k == R.run_key("a run", src) and len(k) == 64
    assert R.run_key("another run", src) != k
    src.write_text("x = 2\n")  # the caller's code changed: a new key, never a stale hit
    assert R.run_key("a run", src) != k


def test_put_then_get_and_the_cache_off_or_unwritable(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    key = R.run_key("a run")
    assert R.get(key) is None
    R.put(key, {"q": 0.1 + 0.2, "nan": math.nan})
    got = R.get(key)
    assert got is not None and got["q"] == 0.1 + 0.2 and math.isnan(got["nan"])  # exact floats
    (cache / key[:2] / f"{key}.json").write_text("not json")
    assert R.get(key) is None  # unreadable: a miss
    monkeypatch.setenv(R.CACHE_ENV, "off")
    R.put(key, {"q": 1.0})
    assert R.get(key) is None
    ro = cache.parent / "read-only"
    ro.write_text("a file where the directory would be")
    monkeypatch.setenv(R.CACHE_ENV, str(ro))
    R.put(key, {"q": 1.0})  # unwritable: left as it is, no error
    assert R.get(key) is None


def _planted(cache: Path) -> list[Path]:
    return sorted(cache.rglob("*.json"))


def test_the_stroke_plans_flow_is_read_back_from_disk(cache: Path) -> None:
    stroke.expected_flow_m3s.cache_clear()
    args = (200.0, 6.0, 3.0, 4e5, 2.0)
    q = stroke.expected_flow_m3s(*args)
    (f,) = _planted(cache)
    assert json.loads(f.read_text()) == {"flow_m3s": q}
    f.write_text(json.dumps({"flow_m3s": 1.25e-5}))  # what a later process finds there
    stroke.expected_flow_m3s.cache_clear()
    assert stroke.expected_flow_m3s(*args) == 1.25e-5
    stroke.expected_flow_m3s.cache_clear()


def test_u_model_is_read_back_from_disk(cache: Path) -> None:
    p = ParameterSet().params()
    sp = Setpoints(200.0, 4.0, 2.0, 4e5, 4.0)
    u = ModelU(p, {"K": 0.01 * p.K}, [sp], 1.0).channel_u(sp)
    (f,) = _planted(cache)
    assert json.loads(f.read_text()) == u
    f.write_text(json.dumps({k: 7.0 for k in CHANNELS}))
    assert ModelU(p, {"K": 0.01 * p.K}, [sp], 1.0).channel_u(sp) == {k: 7.0 for k in CHANNELS}
    other = ModelU(p, {"K": 0.02 * p.K}, [sp], 1.0).channel_u(sp)  # another u: another run
    assert other["flow"] != 7.0 and len(_planted(cache)) == 2
