"""rig.offline.executor: sessions -> model jobs, and jobs run in this process, on local processes or on a
Dask cluster with identical results (a local cluster of 2 spawned worker processes here)."""

import pytest
import yaml
from click.testing import CliRunner

from model import load_params
from model.params import ParameterSet
from rig import session as S
from rig.cli import main
from rig.offline.fit import FitOptions, fit
from rig.offline.fit_data import load_sessions
from rig.offline.executor import Executor, Job, run_job, session_params, session_points

from .test_fit import CONDS, write_synthetic_session

NOMINAL = load_params()
UNREACHABLE = "tcp://127.0.0.1:9"  # the discard port: nothing listens there


@pytest.fixture(scope="module")
def scheduler():
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        yield cluster.scheduler_address


def test_executor_gives_identical_results_everywhere(scheduler):
    jobs = [Job(NOMINAL, c) for c in CONDS]
    with Executor(workers=1) as ex:
        here = ex.map(run_job, jobs)
        assert ex.describe() == "this process"
    with Executor(workers=2) as ex:
        local = ex.map(run_job, jobs)
        assert ex.describe() == "2 local processes"
    with Executor(scheduler=scheduler) as ex:
        dask = ex.map(run_job, jobs)
        assert ex.describe().startswith(f"dask scheduler {scheduler} (2 workers")
    assert here == local == dask  # every number bit for bit, in input order
    assert [d["frequency_hz"] for d in dask] == [c.frequency_hz for c in CONDS]


def test_model_sweep_on_dask_is_identical_to_local_processes(scheduler):
    args = ["model", "sweep", "--frequency", "100:300:50", "--load", "2", "--json"]
    local = CliRunner().invoke(main, args + ["--workers", "2"])
    dask = CliRunner().invoke(main, args + ["--scheduler", scheduler])
    assert local.exit_code == 0 and dask.exit_code == 0, dask.output
    assert local.stdout == dask.stdout
    assert len(yaml.safe_load(dask.stdout)) == 5


def test_fit_on_dask_is_identical_to_local_processes(scheduler, tmp_path):
    true = NOMINAL.replace(lam_s=NOMINAL.lam_s * 0.95, k_R=NOMINAL.k_R * 1.05)
    path = write_synthetic_session(tmp_path, true, CONDS)
    data = load_sessions([path])
    opts = FitOptions(max_evaluations=4)  # the same few iterations on both: enough to compare
    with Executor(workers=2) as ex:
        local = fit(data, ["lam_s", "k_R"], ex, opts)
    with Executor(scheduler=scheduler) as ex:
        dask = fit(data, ["lam_s", "k_R"], ex, opts)
    assert local == dask  # every value, residual and count
    assert local.model_evaluations > 4 * len(CONDS)
    # and the command: the same parameter file, byte for byte
    outs = []
    for extra in (["--workers", "2"], ["--scheduler", scheduler]):
        out = tmp_path / f"fitted_{len(outs)}.yaml"
        r = CliRunner().invoke(
            main,
            ["fit", str(path), "--params", "lam_s", "--max-evals", "3", "--out", str(out), *extra],
        )
        assert r.exit_code == 0, r.output
        outs.append((r.stdout, out.read_text()))
    assert outs[0] == outs[1]


@pytest.mark.parametrize(
    "args", [["model", "sweep", "--frequency", "100"], ["fit", "SESSION", "--params", "lam_s"]]
)
def test_unreachable_scheduler_is_a_clear_error(tmp_path, args):
    path = write_synthetic_session(tmp_path, NOMINAL, CONDS[:2])
    args = [str(path) if a == "SESSION" else a for a in args]
    r = CliRunner().invoke(main, [*args, "--scheduler", UNREACHABLE])
    assert r.exit_code == 2, r.output
    assert f"cannot reach the Dask scheduler at {UNREACHABLE}" in r.output
    assert isinstance(r.exception, SystemExit)  # a message, not a traceback


def test_session_points_and_params(tmp_path):
    ps = ParameterSet().override({"k_R": 6500.0, "c_R": 0.35}, "test")
    path = write_synthetic_session(
        tmp_path,
        NOMINAL,
        CONDS[:3],
        statuses=["completed", "aborted", "completed"],
        params_text=ps.to_yaml(),
    )
    with S.open(path) as sess:
        points = session_points(sess)
        assert [p.index for p in points] == [0, 2]  # the aborted step is skipped
        assert [p.conditions for p in points] == [CONDS[0], CONDS[2]]
        assert all(p.status == "completed" and p.measure_s == 0.3 for p in points)
        assert [p.index for p in session_points(sess, completed_only=False)] == [0, 1, 2]
        # the stored parameter file round-trips (to_yaml writes 12 digits: compare with the text)
        assert session_params(sess) == ParameterSet().override_text(ps.to_yaml(), "x").params()
        assert session_params(sess).k_R == 6500.0
        # then a parameter file, then NAME=VALUE
        f = tmp_path / "p.yaml"
        f.write_text("k_R: 7000\n")
        assert session_params(sess, f).k_R == 7000.0
        assert session_params(sess, f, ["k_R=7500"]).k_R == 7500.0
        assert session_params(sess, f).c_R == 0.35
    # the measured flow is the summary's and what the model said at those parameters
    q = points[0].measured["flow_lpm"]
    assert q == run_job(Job(NOMINAL, CONDS[0], rtol=FitOptions().rtol))["flow_lpm"]


def test_lead_time_reads_the_session_timing_rule(tmp_path):
    """From the start of the drive ramp to the start of the measurement: settle_s in sessions
    recorded with the ramp inside the settle (root attribute settle_includes_ramp), ramp_s +
    settle_s in older ones (no attribute)."""
    steps = [
        {
            "index": 0,
            "frequency_hz": 200.0,
            "vpp_v": 6.0,
            "bias_v": 3.0,
            "accumulator_pa": 4e5,
            "load_kg": 0.0,
            "ramp_s": 0.1,
            "settle_s": 0.4,
            "measure_s": 0.5,
        }
    ]
    leads = {}
    for name, attrs in (("old", {}), ("new", {"settle_includes_ramp": True})):
        w = S.SessionWriter(
            tmp_path / name,
            name,
            steps,
            {"x_L": "m"},
            results={"flow_lpm": "L/min"},
            attrs=attrs,
            autoflush=False,
        )
        w.begin_step(0, t_s=0.0)
        w.end_step(0, "completed", results={"flow_lpm": 1.0}, t_s=0.9)
        with S.open(w.close()) as sess:
            (p,) = session_points(sess)
            leads[name] = (p.settle_includes_ramp, p.lead_s)
    assert leads["old"] == (False, pytest.approx(0.5))
    assert leads["new"] == (True, pytest.approx(0.4))


def _touch(arg: tuple[str, int]) -> int:
    """A job that leaves a mark where it ran (picklable: module level)."""
    from pathlib import Path

    d, k = arg
    (Path(d) / f"ran-{k}").write_text("")
    return k * k


def test_start_map_runs_while_the_caller_works(tmp_path):
    """start_map gives the work to the workers at once (rig report assembles the measured side
    meanwhile) and its results, in input order, when asked; in this process it runs when asked."""
    import time

    items = [(str(tmp_path / "pool"), k) for k in range(6)]
    (tmp_path / "pool").mkdir()
    with Executor(workers=2) as ex:
        wait = ex.start_map(_touch, items)
        deadline = time.monotonic() + 120  # a generous budget on a loaded machine, no measure
        while len(list((tmp_path / "pool").iterdir())) < 6 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(list((tmp_path / "pool").iterdir())) == 6  # all ran before anyone waited
        assert wait() == [k * k for k in range(6)]
    (tmp_path / "here").mkdir()
    with Executor(workers=1) as ex:
        wait = ex.start_map(_touch, [(str(tmp_path / "here"), k) for k in range(3)])
        assert not list((tmp_path / "here").iterdir())  # nothing run yet
        assert wait() == [0, 1, 4]
        assert len(list((tmp_path / "here").iterdir())) == 3
        assert ex.start_map(_touch, [])() == []
