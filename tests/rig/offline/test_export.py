"""`rig export`: MDF4 (read back with asammdf), TDMS (npTDMS), CSV and parquet (pandas) against the
session reader, sample by sample, bit for bit; units, sources, step boundaries, provenance; a
crashed session with flagged samples; bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner

from rig.offline import export as E
from rig import session as S
from rig.cli import main

KINDS = ("channels", "model", "residual")


def _bits(a: np.ndarray) -> np.ndarray:
    """float64 as its bit pattern: equality of these is bit-exactness (NaN included)."""
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.shape == b.shape and np.array_equal(_bits(a), _bits(b))


def _record(out: Path) -> Path:
    """smoke.yaml on the simulated rig with the twin. A loaded machine can trip a fast run on a
    silent flow meter (exit 3: the simulator's matter, not the export's): then once more."""
    for attempt in range(2):
        d = out / f"try{attempt}"
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "rig",
                "run",
                "smoke.yaml",
                "--fast",
                "--rerun",
                "off",
                "--out",
                str(d),
            ],
            capture_output=True,
            text=True,
            timeout=240,
        )
        if r.returncode != 3:
            break
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    (path,) = sorted(d.glob("*.h5"))
    return path


@pytest.fixture(scope="module")
def smoke(tmp_path_factory) -> Path:
    return _record(tmp_path_factory.mktemp("export_smoke"))


@pytest.fixture(scope="module")
def exported(smoke, tmp_path_factory) -> dict[str, list[Path]]:
    d = tmp_path_factory.mktemp("export_out")
    out = {}
    for fmt in E.FORMATS:
        r = CliRunner().invoke(
            main, ["export", str(smoke), "--format", fmt, "--out", str(d / f"x{E.SUFFIX[fmt]}")]
        )
        assert r.exit_code == 0, r.output
        out[fmt] = [Path(line.split()[0]) for line in r.output.splitlines()[1:]]
    return out


def _expected(path: Path):
    """What the session holds, per (kind, channel): per step (time, value, valid), via the reader."""
    with S.open(path) as s:
        steps = [st.index for st in s.steps if st.status != "not run"]
        out = {}
        for kind, chans in s.channels.items():
            for name, units in chans.items():
                out[(kind, name)] = (units, {i: s.channel(i, name, kind) for i in steps})
        summ = s.summary
        files = s.files
        status = s.status
    return steps, out, summ, files, status


# --------------------------------------------------------------------------------------------
# MDF4


def test_mdf4_round_trip_bit_exact(smoke, exported):
    from asammdf import MDF

    steps, exp, summ, files, _ = _expected(smoke)
    (path,) = exported["mdf4"]
    assert path.read_bytes()[:8] == b"MDF     " and path.read_bytes()[8:12] == b"4.10"
    mdf = MDF(path)
    try:
        seen = set()
        for gi, grp in enumerate(mdf.groups):
            names = [c.name for c in grp.channels]
            assert names[0] == "time" and grp.channels[0].unit == "s"  # each group's master
            for name in names[1:]:
                # ignore_invalidation_bits: every sample with its bit (asammdf's default drops the
                # flagged ones)
                sig = mdf.get(name, group=gi, ignore_invalidation_bits=True)
                kind = next(
                    (k for k in ("model", "residual") if name.endswith("_" + k)), "channels"
                )
                base = name if kind == "channels" else name[: -len(kind) - 1]
                units, per_step = exp[(kind, base)]
                t = np.concatenate([per_step[i].t_s for i in steps])
                v = np.concatenate([per_step[i].value for i in steps])
                ok = np.concatenate([per_step[i].valid for i in steps])
                assert _same(sig.timestamps, t), name
                assert _same(sig.samples, v), name
                bad = (
                    np.zeros(v.size, bool)
                    if sig.invalidation_bits is None
                    else np.asarray(sig.invalidation_bits, dtype=bool)
                )
                assert np.array_equal(~bad, ok), name
                assert sig.unit == units, name
                assert sig.source is not None and sig.source.name and sig.comment
                # asammdf has no file validator; its Signal.validate (the check it has: drops
                # the samples whose invalidation bit is set) must keep exactly the valid ones
                assert _same(sig.validate().samples, v[ok]), name
                seen.add((kind, base))
        assert seen == set(exp)  # every channel of every kind, once
        # the sources: the node ids of the built-in simulated rig's file
        assert mdf.get("p_h", group=0).source.path == "node 0x12"
        acq = [g.channel_group.acq_name for g in mdf.groups]
        assert {"measured_can_sync", "measured_analog_input", "measured_flowmeter"} <= set(acq)
        # step boundaries: a begin and an end event per step at the summary's times; an MDF4
        # event's time is an integer sync_base times sync_factor 1e-9: 1 ns resolution
        ev = {(e.name, e.range_type): e.sync_base * e.sync_factor for e in mdf.events}
        for i in steps:
            assert abs(ev[(f"step {i}", 1)] - summ.loc[i, "t_start_s"]) <= 1e-9
            assert abs(ev[(f"step {i}", 2)] - summ.loc[i, "t_end_s"]) <= 1e-9
        att = {
            a.file_name.name
            if hasattr(a.file_name, "name")
            else str(a.file_name): mdf.extract_attachment(k)[0]
            for k, a in enumerate(mdf.attachments)
        }
        for name, text in files.items():
            assert att[name].decode("utf-8") == text
        prov = json.loads(att["provenance.json"])
        assert prov["status"] == "completed" and not prov["crashed"]
        assert prov["sha256_parameters.yaml"] and prov["git_commit"] is not None
        assert (
            "<common_properties>" in mdf.header.comment and "package_version" in mdf.header.comment
        )
    finally:
        mdf.close()


# --------------------------------------------------------------------------------------------
# TDMS


def test_tdms_round_trip_bit_exact(smoke, exported):
    from nptdms import TdmsFile

    steps, exp, summ, files, _ = _expected(smoke)
    (path,) = exported["tdms"]
    f = TdmsFile.read(path)
    assert f.properties["status"] == "completed" and f.properties["crashed"] == 0
    assert f.properties["file_protocol.yaml"] == files["protocol.yaml"]
    assert f.properties["sha256_rig.yaml"]
    n = 0
    for (kind, name), (units, per_step) in exp.items():
        for i in steps:
            g = f[E.tdms_group_name(i, kind)]
            # step boundaries exactly as the summary has them (TDMS stores float64 properties)
            assert g.properties["t_start_s"] == summ.loc[i, "t_start_s"]
            assert g.properties["t_end_s"] == summ.loc[i, "t_end_s"]
            c = g[name]
            assert _same(c[:], per_step[i].value), (i, kind, name)
            assert c.properties["unit_string"] == units
            assert _same(g[c.properties["time_channel"]][:], per_step[i].t_s)
            if "wf_increment" in c.properties:
                # the --fast clock's stamps are uniform: the waveform's own time track equals the
                # recorded stamps to float rounding of k * increment (a few ulps of 2 s)
                tt = c.time_track()
                assert np.max(np.abs(tt - per_step[i].t_s)) < 1e-12
            n += 1
    assert n == len(exp) * len(steps)
    # the CAN SYNC channels of the fast clock are uniform and say so
    assert "wf_increment" in f[E.tdms_group_name(steps[0], "channels")]["p_h"].properties


# --------------------------------------------------------------------------------------------
# CSV and parquet


def _check_tables(frames: dict[str, pd.DataFrame], exp, steps) -> None:
    found = set()
    for tname, df in frames.items():
        kind = next(k for k, lab in E.KIND_LABEL.items() if tname.startswith(lab + "_"))
        for col in df.columns:
            if col in ("step", "time [s]") or col.endswith(" valid"):
                continue
            name, units = col[:-1].split(" [")
            u, per_step = exp[(kind, name)]
            assert units == u
            assert _same(df[col].to_numpy(), np.concatenate([per_step[i].value for i in steps]))
            assert _same(
                df["time [s]"].to_numpy(), np.concatenate([per_step[i].t_s for i in steps])
            )
            assert np.array_equal(
                df["step"].to_numpy(),
                np.concatenate([np.full(per_step[i].t_s.size, i) for i in steps]),
            )
            found.add((kind, name))
    assert found == set(exp)


def _check_results(df: pd.DataFrame, summ: pd.DataFrame) -> None:
    """The results table: each step's result X beside its expanded uncertainty X_U, as the
    session's summary holds them (issue 28)."""
    for x in ("flow_lpm", "flow_meter_lpm", "p_h_mean_mpa", "i_peak_a", "flow_model_lpm"):
        units = {"i_peak_a": "A"}.get(x, "MPa" if x.endswith("_mpa") else "L/min")
        for col in (x, f"{x}_U"):
            got = df[f"{col} [{units}]"].to_numpy()
            assert _same(got, summ[col].to_numpy()), col
    assert np.all(df["flow_lpm_U [L/min]"] > 0)
    assert _same(df["flow_En [1]"].to_numpy(), summ["flow_En"].to_numpy())


def test_csv_and_parquet_round_trip(smoke, exported):
    import pyarrow.parquet as pq

    steps, exp, summ, *_ = _expected(smoke)
    stem = "x_"
    csv = {p.stem[len(stem) :]: pd.read_csv(p, comment="#") for p in exported["csv"]}
    _check_results(csv.pop("results"), summ)
    _check_tables(csv, exp, steps)
    # one table per rate: the CAN sensors and the analog-input node share the SYNC's stamps
    assert "measured_can_sync" in csv and "measured_analog_input" not in csv
    assert {"i_coil [A]", "p_h [Pa]"} <= set(csv["measured_can_sync"].columns)
    par = {p.stem[len(stem) :]: pd.read_parquet(p) for p in exported["parquet"]}
    _check_results(par.pop("results"), summ)
    _check_tables(par, exp, steps)
    schema = pq.read_schema(exported["parquet"][0])
    assert schema.field("p_h [Pa]").metadata[b"unit"] == b"Pa"
    assert json.loads(schema.metadata[b"meha_rig"])["provenance"]["status"] == "completed"


# --------------------------------------------------------------------------------------------
# a crashed session, with flagged samples and an incomplete step

WRITER = textwrap.dedent("""
    import sys, time, numpy as np
    from rig.session import SessionWriter
    steps = [dict(frequency_hz=200.0, vpp_v=4.0, bias_v=2.0, accumulator_pa=4e5, load_kg=0.0,
                  ramp_s=0.05, settle_s=0.1, measure_s=0.1)] * 3
    w = SessionWriter(sys.argv[1], "crash", steps, {"p_h": "Pa", "flow": "m^3/s"},
                      results={"measure_start_s": "s", "measure_end_s": "s"})
    rng = np.random.default_rng(1)
    for i in range(2):
        t = i * 0.3 + np.arange(300) * 1e-3
        w.begin_step(i, t_s=float(t[0]))
        v = rng.normal(4e5, 2e3, t.size)
        ok = np.ones(t.size, bool); ok[10:20] = False; v[10:20] = np.nan   # flagged samples
        w.write_block(i, "channels", "p_h", t, v, ok)
        tf = t[::67]
        w.write_block(i, "channels", "flow", tf, rng.normal(1.6e-5, 1e-7, tf.size))
        if i == 0:
            w.end_step(0, "completed", t_s=float(t[-1]) + 1e-3,
                       results={"measure_start_s": 0.2, "measure_end_s": 0.3})
    w.flush()
    print("ready", flush=True)
    time.sleep(60)
""")


def test_crashed_session_exports_and_says_so(tmp_path):
    from asammdf import MDF
    from nptdms import TdmsFile

    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[3]))
    p = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        assert p.stdout.readline().strip() == "ready"
        os.kill(p.pid, signal.SIGKILL)
    finally:
        p.wait(timeout=30)
    (path,) = sorted(tmp_path.glob("*.h5"))
    with S.open(path) as s:
        assert s.status == "crashed"
        want = {i: s.channel(i, "p_h") for i in (0, 1)}
        assert [st.status for st in s.steps] == ["completed", "incomplete", "not run"]
    out = tmp_path / "c.mf4"
    r = CliRunner().invoke(main, ["export", str(path), "--format", "mdf4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "CRASHED" in r.output
    mdf = MDF(out)
    try:
        assert "CRASHED" in mdf.header.comment
        sig = mdf.get("p_h", ignore_invalidation_bits=True)
        assert _same(sig.samples, np.concatenate([want[0].value, want[1].value]))
        assert np.array_equal(
            ~np.asarray(sig.invalidation_bits, dtype=bool),
            np.concatenate([want[0].valid, want[1].valid]),
        )
        ev = {(e.name, e.range_type): e.sync_base * e.sync_factor for e in mdf.events}
        # the incomplete step has no summary row: its boundaries are its first and last
        # samples (1 ns: the events' resolution)
        assert abs(ev[("step 1", 1)] - want[1].t_s[0]) <= 1e-9
        assert abs(ev[("step 1", 2)] - want[1].t_s[-1]) <= 1e-9
        assert ("step 2", 1) not in ev  # never run: not exported
        prov = json.loads(
            next(
                mdf.extract_attachment(k)[0]
                for k, a in enumerate(mdf.attachments)
                if str(a.file_name).endswith("provenance.json")
            )
        )
        assert prov["crashed"] is True and prov["status"] == "crashed" and "CRASHED" in prov["note"]
    finally:
        mdf.close()
    tout = tmp_path / "c.tdms"
    r = CliRunner().invoke(main, ["export", str(path), "--format", "tdms", "--out", str(tout)])
    assert r.exit_code == 0, r.output
    f = TdmsFile.read(tout)
    assert f.properties["crashed"] == 1 and "CRASHED" in f.properties["description"]
    g = f[E.tdms_group_name(1, "channels")]
    assert g.properties["status"] == "incomplete"
    assert _same(g["p_h"][:], want[1].value)
    assert np.array_equal(g["p_h valid"][:].astype(bool), want[1].valid)


# --------------------------------------------------------------------------------------------
# selection and bad input


def test_steps_and_kinds_select(smoke, tmp_path):
    from nptdms import TdmsFile

    out = tmp_path / "sel.tdms"
    r = CliRunner().invoke(
        main,
        [
            "export",
            str(smoke),
            "--format",
            "tdms",
            "--out",
            str(out),
            "--steps",
            "1-2",
            "--kinds",
            "measured",
        ],
    )
    assert r.exit_code == 0, r.output
    names = [g.name for g in TdmsFile.read(out).groups()]
    assert names == [E.tdms_group_name(1, "channels"), E.tdms_group_name(2, "channels")]


@pytest.mark.parametrize(
    "args, words",
    [
        (["--steps", "7"], ["step 7", "0..2"]),
        (["--steps", "3-1"], ["backwards"]),
        (["--steps", "a"], ["'a'", "allowed"]),
        (["--kinds", "measured,foo"], ["'foo'", "measured, model, residual"]),
    ],
)
def test_bad_options_one_line(smoke, tmp_path, args, words):
    r = CliRunner().invoke(
        main, ["export", str(smoke), "--format", "csv", "--out", str(tmp_path / "x.csv"), *args]
    )
    assert r.exit_code == 2 and "Traceback" not in r.output
    msg = r.output.strip().splitlines()
    assert len(msg) == 1 and all(w in msg[0] for w in words), r.output


def test_bad_files_one_line(tmp_path):
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    for path, word in (
        (tmp_path / "missing.h5", "no such session file"),
        (junk, "not a meha-rig session file"),
    ):
        r = CliRunner().invoke(main, ["export", str(path), "--format", "mdf4"])
        assert r.exit_code == 2 and word in r.output and str(path) in r.output
        assert len(r.output.strip().splitlines()) == 1 and "Traceback" not in r.output


def test_export_never_writes_through_a_planted_symlink(tmp_path, smoke):
    """An output name planted as a symlink to a victim: the export replaces the name, the victim
    is untouched (rig/session/outfiles.py)."""
    victim = tmp_path / "victim.txt"
    victim.write_text("precious")
    out = tmp_path / "x.mf4"
    out.symlink_to(victim)
    r = CliRunner().invoke(main, ["export", str(smoke), "--format", "mdf4", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert victim.read_text() == "precious" and not out.is_symlink() and out.stat().st_size > 1000
