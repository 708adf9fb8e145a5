"""drivers.core.pycan: python-can imported without asammdf, in a fresh interpreter each (the
point is what a process imports)."""

from __future__ import annotations

import subprocess
import sys

import pytest


def _run(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_python_can_works_without_asammdf_and_asammdf_stays_importable():
    pytest.importorskip("asammdf")  # installed with the project; without it the point is moot
    out = _run(
        "import sys\n"
        "from drivers.core.pycan import import_python_can\n"
        "can = import_python_can()\n"
        "print('asammdf' in sys.modules)\n"
        "a = can.Bus(interface='virtual', channel='t', receive_own_messages=True)\n"
        "a.send(can.Message(arbitration_id=0x181, data=b'\\x01\\x02', is_extended_id=False))\n"
        "m = a.recv(1.0)\n"
        "print(hex(m.arbitration_id), m.data.hex())\n"
        "a.shutdown()\n"
        "import canopen\n"
        "print('asammdf' in sys.modules)\n"
        "import asammdf\n"  # held back only during python-can's import
        "print(asammdf.__name__)\n"
    )
    assert out.splitlines() == ["False", "0x181 0102", "False", "asammdf"]


def test_a_plain_import_of_can_does_import_asammdf():
    """The cost this module avoids is real (if python-can stops importing asammdf, this fails
    and the module can go)."""
    pytest.importorskip("asammdf")
    assert _run("import sys, can; print('asammdf' in sys.modules)") == "True"
