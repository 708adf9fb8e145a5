"""The stroke on the served bench (`rig sim serve`), reached as real hardware: the runner asks the
operator to re-centre, the operator (this test) does it through `rig sim set`'s control socket,
the run goes on; x_L never leaves the cylinder (it once ended sweep_200Hz at 3.6 m)."""

from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from rig import session as S
from rig.protocol import load as P
from rig.run import runner as R

RIG = [sys.executable, "-m", "rig"]


@pytest.fixture
def served(tmp_path):
    state = tmp_path / "state.json"
    p = subprocess.Popen(
        RIG + ["sim", "serve", "--json", "--state", str(state)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = p.stdout.readline()
        assert line, p.stderr.read()
        info = json.loads(line)
        info["state"] = str(state)
        yield info
    finally:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(10)
        finally:
            if p.poll() is None:
                p.kill()


def bench_set(info, **changes) -> dict:
    """What `rig sim set` sends: one JSON request on the bench's control socket."""
    host, _, port = info["control"].rpartition(":")
    with socket.create_connection((host, int(port)), timeout=5.0) as c:
        c.sendall((json.dumps({"set": changes}) + "\n").encode())
        reply = json.loads(c.makefile("r").readline())
    assert reply.get("ok"), reply
    return reply


def operator(info, asked, cli=False):
    """The test as the bench's operator: does what each prompt says on the served bench (the
    re-centre with `rig sim set recentre=0` itself if `cli`)."""

    def confirm(text: str) -> bool:
        if "re-centre" in text:
            asked.append(text)
            if cli:
                r = subprocess.run(
                    RIG + ["sim", "set", "recentre=0", "--state", info["state"]],
                    capture_output=True,
                    text=True,
                    timeout=60,
                )
                assert r.returncode == 0 and "recentre = 0 m" in r.stdout, r.stderr
            else:
                bench_set(info, recentre=0.0)  # the piston pushed back to x_L = 0
        elif m := re.search(r"accumulator to ([\d.]+) MPa", text):
            bench_set(info, accumulator_mpa=float(m.group(1)))
        elif m := re.search(r"load mass to ([\d.]+) kg", text):
            bench_set(info, load_kg=float(m.group(1)))
        elif "Remove the load" in text:
            bench_set(info, load_kg=0.0)
        return True

    return confirm


def run(info, proto, tmp_path, asked, cli=False):
    from drivers.bench.rig import Rig

    checked = P.load_on_rig(proto, info["rig_file"])  # the served rig file's cylinder
    assert checked.config.simulated is False
    with Rig.open(info["rig_file"]) as rig:
        out = R.Runner(
            checked.plan,
            rig,
            out_dir=tmp_path / "s",
            confirm=operator(info, asked, cli),
            progress=False,
            echo=lambda line: None,
            handle_signals=False,
            limits=checked.limits,
        ).run()
    return checked.plan, out


def x_l_range(path, n_steps) -> tuple[float, float]:
    with S.open(path) as s:
        xs = [s.channel(i, "x_L") for i in range(n_steps)]
    v = np.concatenate([c.value[c.valid] for c in xs])
    return float(v.min()), float(v.max())


def test_the_operator_recentres_when_asked_and_the_run_goes_on(served, tmp_path):
    proto = tmp_path / "p.yaml"
    proto.write_text(
        textwrap.dedent("""\
        name: stroke_served
        description: "five 0.9 s steps at 6 Vpp: ~0.1 m of stroke each, 0.355 m of room"
        limits: {max_pressure_mpa: 4, max_coil_current_a: 5, max_vpp_v: 8, min_frequency_hz: 1,
                 max_frequency_hz: 450, max_load_kg: 18}
        defaults: {vpp_v: 6, bias_v: 3, accumulator_mpa: 0.4, load_kg: 0, settle_s: 0.4,
                   measure_s: 0.5, ramp_s: 0.1}
        sweeps:
          - axis: frequency_hz
            values: [150, 175, 200, 225, 250]
        """)
    )
    asked: list[str] = []
    plan, out = run(served, proto, tmp_path, asked, cli=True)
    if out.status != "completed":
        with S.open(out.path) as s:
            print(s.events[["kind", "t_s", "step", "message"]].to_string())
    assert out.status == "completed", out.reason
    assert asked and re.search(r"x_L now 0\.\d{3} m", asked[0]) and "press Enter" in asked[0]
    lo, hi = x_l_range(out.path, len(plan))
    assert -0.035 <= lo and hi <= 0.355  # inside the trip limits (the served rig file's)
    with S.open(out.path) as s:
        msgs = s.events["message"].tolist()
    assert sum("re-centred by the operator" in m for m in msgs) == len(asked)


def test_sweep_200hz_stays_inside_the_stroke(served, tmp_path):
    """The issue's run: 36 steps of 0.9 s on the served bench (it ended at x_L = 3.6 m)."""
    asked: list[str] = []
    plan, out = run(served, "sweep_200Hz", tmp_path, asked)
    if out.status != "completed":
        with S.open(out.path) as s:
            print(s.events[["kind", "t_s", "step", "message"]].tail(12).to_string())
    assert out.status == "completed", (out.reason, out.steps_done, asked)
    # ~0.05-0.1 m a step at the light loads, less at the heavy ones, 0.355 m from x_L = 0: the
    # operator was asked to re-centre (3 to 5 times seen, with the commissioning probe's travel)
    assert len(plan) == 36 and len(asked) >= 2
    lo, hi = x_l_range(out.path, len(plan))
    assert -0.035 <= lo and hi <= 0.355
