"""Commands reading their sessions from a catalog: `rig trend --catalog URL --where ...` gives
the same table as `rig trend` over the files, also with the fits on a Dask cluster
(--scheduler), and `rig export --catalog` the same tables (the sessions read through Tiled's
client)."""

from __future__ import annotations

from pathlib import Path

from click.testing import CliRunner

from rig.cli import main as rig_cli

from tests.rig.catalog.helpers import tiled_server
from tests.rig.offline.test_trend import _record

FIT = ["--params", "k_R", "--baseline", "2", "--max-evals", "6"]


def _trend(args: list[str], out: Path, env: dict[str, str], where: str = "--workers=1") -> str:
    r = CliRunner().invoke(rig_cli, ["trend", *args, "--out", str(out), *FIT, where], env=env)
    assert r.exit_code == 0, r.output
    return out.with_suffix(".csv").read_text()


def test_trend_over_the_catalog_is_the_trend_over_the_files(tmp_path):
    bench = tmp_path / "bench-1"
    paths = _record(bench, range(1, 3), [])
    other = _record(tmp_path / "bench-2", range(3, 4), [])  # a session the query leaves out
    with tiled_server([bench, tmp_path / "bench-2"]) as s:
        env = {"TILED_API_KEY": s.api_key, "XDG_CACHE_HOME": str(tmp_path / "cache")}
        r = CliRunner().invoke(
            rig_cli, ["catalog", "register", str(bench), str(other[0]), "--catalog", s.url], env=env
        )
        assert r.exit_code == 0, r.output
        assert r.output.count(": registered") == 3, r.output  # same file names, two benches
        over_files = _trend([str(p) for p in paths], tmp_path / "files" / "trend.html", env)
        where = f"protocol == 'smoke' and file.path != '{other[0].resolve()}'"
        over_catalog = _trend(
            ["--catalog", s.url, "--where", where], tmp_path / "cat" / "trend.html", env
        )
        # and the fits on a Dask cluster (rig.offline.executor), the sessions read through Tiled
        import distributed

        with distributed.LocalCluster(
            n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster:
            on_dask = _trend(
                ["--catalog", s.url, "--where", where],
                tmp_path / "dask" / "trend.html",
                env,
                f"--scheduler={cluster.scheduler_address}",
            )
        # rig export of the one session a query finds: the tables of the file's export
        one = f"file.name == '{paths[0].name}' and rig == 'simulated MEHA rig'"
        for args, d in (([str(paths[0])], "files"), (["--catalog", s.url, "--where", one], "cat")):
            r = CliRunner().invoke(
                rig_cli,
                ["export", *args, "--format", "csv", "--out", str(tmp_path / d / "x")],
                env=env,
            )
            assert r.exit_code == 0, r.output
    assert over_catalog == over_files
    assert on_dask == over_files
    tables = sorted(p.name for p in (tmp_path / "files").glob("x_*"))
    assert tables and tables == sorted(p.name for p in (tmp_path / "cat").glob("x_*"))
    for t in tables:  # the same but for the moment of the export
        a, b = ((tmp_path / d / t).read_text().splitlines() for d in ("cat", "files"))
        drop = [i for i, line in enumerate(b) if line.startswith("# exported_at:")]
        assert len(drop) == 1 and len(a) == len(b), t
        assert [x for i, x in enumerate(a) if i not in drop] == [
            x for i, x in enumerate(b) if i not in drop
        ], t
    assert over_files.count("\n") == 1 + len(paths)  # a header and one row per session
    # read through Tiled's client node by node: no copy of a session file anywhere
    assert not list((tmp_path / "cache").rglob("*.h5"))
    assert sorted(p.name for p in tmp_path.rglob("*.h5")) == sorted(
        p.name for p in [*paths, *other]
    )
