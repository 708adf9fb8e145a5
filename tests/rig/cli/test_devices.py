"""`rig devices` when an instrument stops answering while it is read: one line naming the
instrument and what it was asked, exit 1, never a traceback (seen at load: an SDO read of a
pressure transmitter without an answer came out as canopen's traceback)."""

from __future__ import annotations

from click.testing import CliRunner

from drivers.canopen.pressure import PressureTransducer
from drivers.core.errors import InstrumentTimeout
from rig.cli.devices import devices


def test_an_sdo_without_an_answer_is_one_line(monkeypatch):
    def silent(self):
        raise InstrumentTimeout(self.label, "SDO read 0x6130:01", "no SDO answer from node 0x14")

    monkeypatch.setattr(PressureTransducer, "read_now", silent)
    res = CliRunner().invoke(devices, [])  # the built-in simulated rig, in this process
    assert res.exit_code == 1, res.output
    assert "Traceback" not in res.output
    assert res.exception is None or isinstance(res.exception, SystemExit)
    last = res.output.strip().splitlines()[-1]
    assert (
        last.startswith("Error: reading the instruments failed: ") and "SDO read 0x6130:01" in last
    )


def test_each_instrument_is_read_once_so_a_later_silence_cannot_break_the_listing(monkeypatch):
    """The old command read every instrument's rows twice (once for --json, once to print them;
    the status read before both), the last time outside its error guard: a transmitter that
    answered the status and the rows and then fell silent gave a traceback. Now the rows printed
    are the rows read (reads: the status's and the rows', two)."""
    real = PressureTransducer.read_now
    calls: dict[int, int] = {}

    def once(self):
        calls[id(self)] = calls.get(id(self), 0) + 1
        if calls[id(self)] > 2:
            raise InstrumentTimeout(self.label, "SDO read 0x6130:01", "no SDO answer")
        return real(self)

    monkeypatch.setattr(PressureTransducer, "read_now", once)
    res = CliRunner().invoke(devices, [])
    assert res.exit_code == 0, res.output
    assert "Traceback" not in res.output
    assert calls and set(calls.values()) == {2}


def test_a_probe_not_judged_is_said_by_devices_check(monkeypatch):
    """`rig devices --check` outside a run: a probe whose samples covered too little of its
    window (a machine short of CPU) gives no check; the command says so (it was dropped)."""
    import json

    from rig.run import probe_checks

    monkeypatch.setattr(probe_checks, "thin_channel", lambda probe, tol: ("x_L", 0.01))
    res = CliRunner().invoke(devices, ["--check"])
    assert res.exit_code == 0, res.output
    notes = [ln for ln in res.output.splitlines() if ln.startswith("note: ")]
    assert len(notes) == 1 and "probe was not judged: x_L's samples covered 1 %" in notes[0]
    res = CliRunner().invoke(devices, ["--check", "--json"])
    assert res.exit_code == 0, res.output
    said = json.loads(res.output)["commissioning_notes"]
    assert len(said) == 1 and "not judged" in said[0]
