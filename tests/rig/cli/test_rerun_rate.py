"""`--rerun-rate HZ|full` (rig/cli/rerun_rate.py) on `rig run` and `rig replay`: a bad value is one
line naming the option and the allowed range, exit 2, before anything is touched; the default is
the stream's (rig.live.stream_envelope.DEFAULT_RATE_HZ)."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from rig.cli.replay import replay
from rig.cli.rerun_rate import DEFAULT_HZ
from rig.cli.run import run
from rig.live.stream_envelope import DEFAULT_RATE_HZ


def test_the_cli_default_is_the_stream_s():
    assert DEFAULT_HZ == DEFAULT_RATE_HZ
    for cmd in (run, replay):
        opt = next(p for p in cmd.params if p.name == "rerun_rate")
        assert opt.default == f"{DEFAULT_RATE_HZ:g}"


@pytest.mark.parametrize("value", ["0", "fast", "1e6", "-25"])
def test_a_bad_rate_is_one_line_and_exit_2(tmp_path, value):
    for cmd, args in ((run, ["smoke.yaml", "--out", str(tmp_path)]), (replay, ["x.h5"])):
        res = CliRunner().invoke(cmd, [*args, "--rerun-rate", value])
        assert res.exit_code == 2, res.output
        err = [ln for ln in res.output.splitlines() if ln.startswith("Error")]
        assert len(err) == 1 and "'--rerun-rate'" in err[0], res.output
        assert "'full' or a rate in Hz from 1 to 1000" in err[0] and value in err[0]
        assert "Traceback" not in res.output
    assert not list(tmp_path.iterdir())  # no session begun
