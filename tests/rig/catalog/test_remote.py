"""The commands read a catalog's sessions through Tiled's client node by node, not as files
(rig.catalog.views on the server, rig.catalog.remote on the client): `rig fit` and `rig report`
over the catalog give what they give over the files; a fit's bytes are the summary and texts, no
samples and no file; a slice of a channel travels alone; every channel read through Tiled is the
reader's."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from rig import session as S
from rig.catalog import client as C
from rig.cli import main as rig_cli

from tests.rig.catalog.helpers import T0, bench_session, tiled_server
from tests.rig.offline.test_trend import _record


@dataclass
class Traffic:
    """What came over HTTP: each request's path and the bytes of its body, as received."""

    paths: list[str] = field(default_factory=list)
    urls: list[str] = field(default_factory=list)
    bytes: int = 0


@contextmanager
def counted(monkeypatch: pytest.MonkeyPatch) -> Iterator[Traffic]:
    """Count what every httpx transport receives (Tiled's client sends through httpx)."""
    seen = Traffic()
    send = httpx.HTTPTransport.handle_request

    class Counting(httpx.SyncByteStream):
        def __init__(self, inner: httpx.SyncByteStream) -> None:
            self.inner = inner

        def __iter__(self) -> Iterator[bytes]:
            for chunk in self.inner:
                seen.bytes += len(chunk)
                yield chunk

        def close(self) -> None:
            self.inner.close()

    def handle(self: httpx.HTTPTransport, request: httpx.Request) -> httpx.Response:
        r = send(self, request)
        seen.paths.append(request.url.path)
        seen.urls.append(str(request.url))
        r.stream = Counting(r.stream)  # type: ignore[arg-type]
        return r

    with monkeypatch.context() as m:
        m.setattr(httpx.HTTPTransport, "handle_request", handle)
        yield seen


@pytest.fixture(scope="module")
def catalog(tmp_path_factory):
    base = tmp_path_factory.mktemp("remote")
    bench = base / "bench-1"
    paths = _record(bench, range(1, 3), [])
    with tiled_server([bench]) as s:
        assert [r.outcome for r in C.register_paths(s.url, paths, s.api_key)] == ["registered"] * 2
        yield s, paths, base


def _env(s, base: Path) -> dict[str, str]:
    return {
        "TILED_API_KEY": s.api_key,
        "XDG_CACHE_HOME": str(base / "cache"),
        "RIG_MODEL_CACHE": str(base / "model-runs"),
    }


FIT = ["--params", "k_R", "--max-evals", "6", "--workers", "1"]


def _fit(args: list[str], out: Path, env: dict[str, str]) -> dict:
    r = CliRunner().invoke(rig_cli, ["fit", *args, *FIT, "--out", str(out)], env=env)
    assert r.exit_code == 0, r.output
    return yaml.safe_load(out.read_text())


def _without_paths(doc: dict) -> dict:
    """The fitted file but for where the sessions were read from (and the command line)."""
    doc = json.loads(json.dumps(doc))
    for s in doc["fit"]["sessions"]:
        assert s.pop("path")
    doc["fit"].pop("command", None)
    return doc


def test_fit_over_the_catalog_is_the_fit_over_the_files_and_reads_no_samples(
    catalog, tmp_path, monkeypatch
):
    s, paths, base = catalog
    env = _env(s, base)
    over_files = _fit([str(p) for p in paths], tmp_path / "files.yaml", env)
    with counted(monkeypatch) as seen:
        over_catalog = _fit(
            ["--catalog", s.url, "--where", "protocol == 'smoke'"], tmp_path / "cat.yaml", env
        )
    # the fit needs each step's summary row and the stored parameter file: no sample and no file
    # travels (today's earlier path fetched each session's raw file: its bytes at least)
    assert not [p for p in seen.paths if "/asset/" in p or "/array/" in p], seen.paths
    files_bytes = sum(p.stat().st_size for p in paths)
    # what a whole-file read must fetch at least is the files' bytes; these sessions are short
    # (--fast), their texts (protocol, rig, parameter files: ~20 kB) half of the file or less
    assert 0 < seen.bytes < files_bytes / 2, (seen.bytes, files_bytes)
    assert _without_paths(over_catalog) == _without_paths(over_files)
    assert [x["sha256"] for x in over_catalog["fit"]["sessions"]] == [
        C.session_metadata(p)["file"]["sha256"] for p in sorted(paths)
    ]
    assert over_catalog["fit"]["command"].startswith(f"rig fit --catalog {s.url} --where ")


def test_a_slice_of_a_channel_travels_alone_and_channels_are_the_readers(catalog, monkeypatch):
    s, paths, _base = catalog
    root = C.connect(s.url, s.api_key)
    (src,) = [x for x in C.sources(C.search(root, None), s.url) if x.path.endswith(paths[0].name)]
    remote = src.open_session()
    with S.open(paths[0]) as local:
        # the reader's API, every public name of it (the commands take either)
        public = {n for n in dir(local) if not n.startswith("_")}
        assert public - set(dir(remote)) == set()
        assert remote.step_channels(1) == local.step_channels(1)
        for i in range(local.n_steps):
            for kind, names in local.step_channels(i).items():
                for name in names:
                    a, b = remote.channel(i, name, kind), local.channel(i, name, kind)
                    assert a.units == b.units
                    for x, y in ((a.t_s, b.t_s), (a.value, b.value), (a.valid, b.valid)):
                        np.testing.assert_array_equal(x, y)
            assert remote.measure_window(i) == local.measure_window(i)
        assert remote.summary.equals(local.summary)
        assert list(remote.summary.index) == list(local.summary.index)
        assert remote.files == local.files and remote.meta == local.meta
        i = max(range(local.n_steps), key=lambda k: local.channel(k, "p_h").t_s.size)
        whole = local.channel(i, "p_h")
        node = root[C.catalog_key(C.session_metadata(paths[0]))]["reader"]["steps"][str(i)]
        node = node["channels"]["p_h"]
    assert whole.t_s.size > 500  # a channel worth slicing
    with counted(monkeypatch) as seen:
        part = node[:, 100:116]  # Tiled's array client: the slice is asked for, nothing else
    np.testing.assert_array_equal(part[0], whole.t_s[100:116])
    np.testing.assert_array_equal(part[1], whole.value[100:116])
    # 3 x 16 float64 (384 bytes) and the response's framing; the whole channel is 24 bytes a sample
    assert seen.bytes < whole.t_s.size * 24 / 10, (seen.bytes, whole.t_s.size)


def _report(args: list[str], out: Path, env: dict[str, str]) -> dict:
    r = CliRunner().invoke(
        rig_cli, ["report", *args, "--out", str(out), "--no-ablations", "--workers", "1"], env=env
    )
    assert r.exit_code == 0, r.output
    return json.loads(out.with_suffix(".json").read_text())


def _report_body(doc: dict) -> dict:
    """The report but for its own record (times, cache) and where the sessions were read from."""
    doc = {k: v for k, v in doc.items() if k != "report"}
    for sess in doc.get("sessions", []):
        assert sess.pop("path")
    return doc


def test_report_over_the_catalog_is_the_report_over_the_files(catalog, tmp_path):
    s, paths, base = catalog
    env = _env(s, base)
    one = f"file.name == '{paths[0].name}'"
    over_files = _report([str(paths[0])], tmp_path / "files" / "r.html", env)
    over_catalog = _report(["--catalog", s.url, "--where", one], tmp_path / "cat" / "r.html", env)
    assert over_files["sessions"] and over_files["sessions"][0]["steps"]
    assert _report_body(over_catalog) == _report_body(over_files)


def _long_session(directory: Path, n: int) -> Path:
    """A closed session of one step whose two channels have n samples each."""
    plan = [{"frequency_hz": 200.0, "vpp_v": 4.0, "settle_s": 0.1, "measure_s": 0.1}]
    w = S.SessionWriter(
        directory,
        "long",
        plan,
        {"p_h": "Pa", "flow": "m^3/s"},
        started=T0,
        attrs={"rig_name": "bench-long"},
        autoflush=False,
    )
    w.begin_step(0, t_s=0.0)
    block = 50_000
    for a in range(0, n, block):
        t = (a + np.arange(min(block, n - a))) * 1e-3
        w.write_block(0, "channels", "p_h", t, 1e5 + np.sin(t))
        w.write_block(0, "channels", "flow", t, np.full(t.size, 1e-6))
    w.end_step(0, "completed", t_s=n * 1e-3)
    return w.close("completed")


def test_a_long_channel_travels_in_chunks(catalog, monkeypatch):
    from rig.catalog import remote, views

    s, paths, _base = catalog
    p = _long_session(paths[0].parent, 3 * views.CHUNK_SAMPLES + 123)
    C.register_paths(s.url, [p], s.api_key)
    (src,) = C.sources(C.search(C.connect(s.url, s.api_key), "rig == 'bench-long'"), s.url)
    r = src.open_session()
    # the client asks for at most one server chunk a request (3 x CHUNK_SAMPLES float64)
    monkeypatch.setattr(remote, "REQUEST_BYTES", 3 * views.CHUNK_SAMPLES * 8)
    before = s.log.stat().st_size
    with counted(monkeypatch) as seen:
        got = r.channel(0, "p_h")
    # Tiled's client asks for the chunks from several threads: the server served each at once
    # (a file opened twice with other HDF5 locking flags was a 500, hidden by the client's retry)
    with s.log.open("rb") as f:
        f.seek(before)
        assert b"Internal Server Error" not in f.read()
    with S.open(p) as local:
        want = local.channel(0, "p_h")
    np.testing.assert_array_equal(got.t_s, want.t_s)
    np.testing.assert_array_equal(got.value, want.value)
    # 3 whole chunks and the 123 samples left, each asked for (once, but a request the loaded
    # machine timed out is asked for again by Tiled's client: the same URL)
    arrays = sorted({q for q in seen.urls if "/array/" in q})
    assert len(arrays) == 4, arrays


def test_a_session_gone_from_the_server_is_one_line(catalog, tmp_path):
    s, paths, base = catalog
    p = bench_session(paths[0].parent, "gone", "bench-gone", "MEHA-0009", 7)
    C.register_paths(s.url, [p], s.api_key)
    p.unlink()
    r = CliRunner().invoke(
        rig_cli,
        ["fit", "--catalog", s.url, "--where", "rig == 'bench-gone'", *FIT],
        env=_env(s, base),
    )
    assert r.exit_code == 2, r.output
    # one line of ours; Tiled's client says on stderr that it retried the server's 500 first
    lines = [x for x in r.output.strip().splitlines() if x != "Retrying…"]
    assert len(lines) == 1 and "Traceback" not in r.output, r.output
    assert "cannot be read from the catalog" in lines[0] and p.name in lines[0], r.output
