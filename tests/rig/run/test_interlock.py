"""An interlock trip: the run ends in the safe state, and the latching reset is the operator's
(rig/run/interlock.py): asked after the safe state, sent once on a yes, never on its own, never
by --yes. On the fake rig, then on the simulated rig with its amplifier's own interlock."""

from __future__ import annotations

import pytest
import yaml

from drivers.bench.fake import FakeRig
from drivers.bench.rigfile import builtin_path
from rig import session as S
from rig.run import interlock
from rig.run import runner as R
from tests.rig.run.test_runner import plan_of, protocol_text, run_fake


def _interlock_events(path) -> list[str]:
    with S.open(path) as s:
        ev = s.events
        return list(ev.loc[ev["kind"] == "interlock", "message"])


@pytest.mark.parametrize("simulated", [False, True])
def test_the_reset_is_asked_after_the_safe_state_and_sent_on_yes(tmp_path, simulated):
    rig = FakeRig(simulated=simulated)
    rig.interlock_at = 0.1
    asked = []

    def confirm(text):
        if text != interlock.PROMPT:
            return True  # a step's prompt (the accumulator, the load)
        asked.append((text, rig.names().count("safe_state")))
        return True

    _, rig, out = run_fake(tmp_path, rig=rig, confirm=confirm)
    assert out.status == "aborted" and "interlock_open" in out.reason
    assert out.trip is not None and interlock.tripped(out.trip)
    assert [a[0] for a in asked] == [interlock.PROMPT]
    assert asked[0][1] >= 2  # after the trip's safe state and the cleanup's
    names = rig.names()
    assert names.count("reset_interlock") == 1
    assert names.index("reset_interlock") > len(names) - 1 - names[::-1].index("safe_state")
    assert "reads closed" in _interlock_events(out.path)[0]


def _eof() -> bool:
    raise EOFError


@pytest.mark.parametrize("answer", [lambda: False, _eof], ids=["no", "EOF"])
def test_no_answer_sends_no_reset(tmp_path, answer):
    rig = FakeRig(simulated=False)
    rig.interlock_at = 0.1
    confirm = lambda text: answer() if text == interlock.PROMPT else True  # noqa: E731
    _, rig, out = run_fake(tmp_path, rig=rig, confirm=confirm)
    assert out.status == "aborted" and "reset_interlock" not in rig.names()
    assert "not reset (the operator did not confirm)" in _interlock_events(out.path)[0]


def test_yes_never_resets_and_says_the_operator_must(tmp_path):
    lines: list[str] = []
    rig = FakeRig(simulated=False)
    rig.interlock_at = 0.1
    _, rig, out = run_fake(
        tmp_path,
        rig=rig,
        yes=True,
        echo=lines.append,
        confirm=lambda text: pytest.fail(f"asked despite --yes: {text}"),
    )
    assert out.status == "aborted" and "reset_interlock" not in rig.names()
    assert interlock.NEEDS_OPERATOR in lines
    assert _interlock_events(out.path) == [interlock.NEEDS_OPERATOR]


def test_another_trip_asks_nothing(tmp_path):
    rig = FakeRig(simulated=False)
    rig.check_fault_at = 0.1  # an over-temperature
    asked = []
    _, rig, out = run_fake(tmp_path, rig=rig, confirm=lambda t: asked.append(t) or True)
    assert interlock.PROMPT not in asked
    assert out.status == "aborted" and "reset_interlock" not in rig.names()


# --------------------------------------------------------------------------------------------
# the simulated rig (--fast): its amplifier's latching interlock, tripped by the fault schedule


def _rig_file(tmp_path, at_s: float):
    d = yaml.safe_load(builtin_path().read_text())
    d["simulation"]["faults"] = [{"at_s": at_s, "instrument": "amplifier", "fault": "interlock"}]
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(d))
    return f


@pytest.mark.parametrize("answer", ["no", "yes", "--yes"])
def test_interlock_trip_on_the_simulated_amplifier(tmp_path, answer):
    from drivers.bench.rig import Rig
    from drivers.core.errors import InstrumentFault

    plan = plan_of(protocol_text(steps="[200]", settle=0.3, measure=0.5))
    rig = Rig.open(_rig_file(tmp_path, 0.4), fast=True)
    amp = rig.sim["amplifier"]
    asked: list[int] = []

    def operator(text: str) -> bool:
        asked.append(amp.frames_by_command.get(0x54, 0))
        if answer == "yes":
            amp.close_interlock()  # the operator closes the loop, then says yes
        return answer == "yes"

    try:
        out = R.Runner(
            plan,
            rig,
            out_dir=tmp_path / "s",
            progress=False,
            echo=lambda line: None,
            close_rig=False,
            yes=answer == "--yes",
            confirm=operator,
        ).run()
        assert out.status == "aborted" and "interlock_open" in out.reason, out.reason
        assert not amp.enabled and not rig.sim["generator"].state.output_on  # the safe state
        assert asked == ([] if answer == "--yes" else [0])  # nothing sent before the answer
        if answer == "yes":
            assert amp.frames_by_command.get(0x54, 0) == 1 and not amp.latched
            rig.drive_on()  # the amplifier usable again
            assert amp.enabled
        else:
            assert amp.frames_by_command.get(0x54, 0) == 0 and amp.latched
            with pytest.raises(InstrumentFault, match="interlock_open"):
                rig.drive_on()
            assert not amp.enabled
        rig.safe_state()
    finally:
        rig.close()


@pytest.mark.parametrize("how", ["y", "--yes"])
def test_rig_run_rehearses_the_interlock_reset(tmp_path, how):
    """`rig run` on the simulated rig with the loop opened and closed again by the schedule: the
    operator's "y" on the terminal resets it (the interlock reads closed); --yes does not."""
    from click.testing import CliRunner

    from rig.cli.run import run

    d = yaml.safe_load(builtin_path().read_text())
    d["simulation"]["faults"] = [
        {"at_s": 1.0, "instrument": "amplifier", "fault": "interlock"},
        # the same instant, in this order: a momentary opening; the trip stays latched (at a later
        # time, a run on a virtual clock ends at the trip before that time comes)
        {"at_s": 1.0, "instrument": "amplifier", "fault": "interlock_closed"},
    ]
    f = tmp_path / "rig.yaml"
    f.write_text(yaml.safe_dump(d))
    args = ["smoke.yaml", "--fast", "--rig", str(f), "--rerun", "off", "--no-twin"]
    args += ["--out", str(tmp_path / "s")] + (["--yes"] if how == "--yes" else [])
    res = CliRunner().invoke(run, args, input="y\n" if how == "y" else "")
    assert res.exit_code == 3, res.output  # aborted: a trip is a trip
    assert "interlock_open" in res.output
    if how == "y":
        assert interlock.PROMPT in res.output and "the interlock reads closed" in res.output
    else:
        assert interlock.PROMPT not in res.output and interlock.NEEDS_OPERATOR in res.output
    path = next((tmp_path / "s").glob("*.h5"))
    assert len(_interlock_events(path)) == 1


def test_a_latched_interlock_does_not_refuse_connect_and_the_run_asks(tmp_path, monkeypatch):
    """Latched before the rig connects (the amplifier comes up latched, as after a trip the last
    run left: the fault schedule counts from the run's start, so it cannot do this): the rig
    opens with the drive refused, so a run trips at once and offers the reset."""
    from drivers.amplifier.sim import SimAmplifier
    from drivers.bench.rig import Rig
    from drivers.core.errors import InstrumentFault

    made = SimAmplifier.__init__

    def latched(self, *a, **k) -> None:
        made(self, *a, **k)
        self.trip_interlock()  # the loop opened, the trip latched ...
        self.close_interlock()  # ... and the loop closed again: 0x54 still needed

    monkeypatch.setattr(SimAmplifier, "__init__", latched)
    with Rig.open(None, fast=True) as rig:  # (fast: the simulation in this process)
        assert "power amplifier: interlock open (the drive is refused)" in rig.progress()
        with pytest.raises(InstrumentFault, match="interlock_open"):
            rig.drive_on()
        assert not rig.sim["amplifier"].enabled
        plan = plan_of(protocol_text(steps="[200]", settle=0.3, measure=0.5))
        asked: list[str] = []
        out = R.Runner(
            plan,
            rig,
            out_dir=tmp_path / "s",
            progress=False,
            echo=lambda line: None,
            close_rig=False,
            confirm=lambda text: asked.append(text) or True,
        ).run()
        assert out.status == "aborted" and "interlock_open" in out.reason
        assert asked == [interlock.PROMPT]
        rig.drive_on()  # reset by the operator: usable again
        assert rig.sim["amplifier"].enabled
        rig.safe_state()


@pytest.mark.parametrize("where", ["check_rig", "runner"])
def test_an_interlock_opened_in_the_probe_is_the_trip_not_a_sensor_verdict(
    tmp_path, monkeypatch, where
):
    """The loop opens in the commissioning probe (0.8 s: the probe runs ~0.4-1.0 s) and the
    amplifier's poller does not read it before the probe ends (its cadence made 30 s here; at
    load, a late poll did this). The probe's end reads the amplifier's faults itself: the run
    trips on interlock_open. Before, the probe's checks judged a drive that went off (fresh-clone
    CI, at load: "v_L ... 6.96 mm/s apart", the position sensor blamed)."""
    import drivers.bench.rig_pollers as rig_mod
    from drivers.bench.rig import Rig
    from rig.protocol.limits import effective_limits
    from rig.run.probe import check_rig
    from rig.run.results import Trip

    monkeypatch.setattr(rig_mod, "AMP_POLL_S", 30.0)
    plan = plan_of(protocol_text(steps="[200]", settle=0.3, measure=0.5))
    with Rig.open(_rig_file(tmp_path, 0.8), fast=True) as rig:
        if where == "check_rig":
            with pytest.raises(Trip) as got:
                check_rig(rig, effective_limits(plan, rig.config))
            assert got.value.faults == ("interlock_open",), got.value
        else:
            out = R.Runner(
                plan,
                rig,
                out_dir=tmp_path / "s",
                progress=False,
                echo=lambda line: None,
                close_rig=False,
                yes=True,
            ).run()
            assert out.status == "aborted" and "interlock_open" in out.reason, out.reason
            assert out.trip is not None and interlock.tripped(out.trip)
        assert not rig.sim["amplifier"].enabled  # the safe state
