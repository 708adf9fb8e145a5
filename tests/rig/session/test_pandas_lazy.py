"""rig.session without pandas until a frame is made: a run's process (the writer, the runner, the
stroke plan's model-run store) and `rig check` never import it (0.75 s of importtime at load
10); reading a session's tables as frames does. In a fresh interpreter (what a process imports)."""

from __future__ import annotations

import subprocess
import sys


def _run(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_a_runs_modules_do_not_import_pandas_and_a_frame_does(tmp_path):
    out = _run(
        "import sys\n"
        "import rig.session, rig.run.runner, rig.protocol.stroke, rig.cli.run, drivers.bench.rig\n"
        "from rig.session import model_runs\n"
        "print('pandas' in sys.modules)\n"
        "import numpy as np\n"
        "from rig.session.frames import events_frame\n"
        "from rig.session.layout import _EVENT_DT\n"
        "df = events_frame(np.zeros(0, dtype=_EVENT_DT), None)\n"
        "print('pandas' in sys.modules, type(df).__name__, len(df))\n"
    )
    assert out.splitlines() == ["False", "True DataFrame 0"]


def test_no_events_give_an_empty_residual_windows_frame():
    """(A session without event texts: its residual windows are an empty frame, not an error.)"""
    from rig.session.frames import residual_windows_frame

    df = residual_windows_frame(None, {"p_ch": "Pa"})
    assert df.shape == (0, 0) and df.attrs["units"] == {}
