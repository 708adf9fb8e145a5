"""Every safe state of a run has its attempts on record (rig/run/records.py
`safe_attempts_event`): the initial one, the one after a trip, and the one at the end, each
attempt with its part, number, times since the safe state began and outcome."""

from __future__ import annotations

import json

from drivers.bench.fake import FakeRig
from rig import session as S

from tests.rig.run.test_runner import run_fake


def attempts_records(path) -> list[dict]:
    with S.open(path) as s:
        ev = s.events
        return [json.loads(m) for m in ev.loc[ev["kind"] == "safe_state_attempts", "message"]]


def test_a_completed_run_records_the_attempts_of_its_first_and_last_safe_state(tmp_path):
    _, _, out = run_fake(tmp_path)
    assert out.status == "completed"
    recs = attempts_records(out.path)
    assert [r["when"] for r in recs] == ["before the run", "at the end of the run"]
    for r in recs:
        assert {(a["part"], a["attempt"], a["ok"]) for a in r["attempts"]} == {
            ("generator", 1, True),
            ("amplifier", 1, True),
        }
        assert all(a["t_start_ms"] <= a["t_end_ms"] for a in r["attempts"])


def test_a_trip_records_the_attempts_after_it_and_a_failed_part(tmp_path):
    rig = FakeRig()
    rig.spike = (0.4, "p_h", 5e6)

    def amplifier_gone(t: float) -> None:  # (after the initial safe state, before the trip)
        if t >= 0.35 and not rig.safe_state_errors:
            rig.safe_state_errors.append("amplifier standby failed after 3 attempts: no reply")

    rig.on_read = amplifier_gone
    _, _, out = run_fake(tmp_path, rig=rig)
    assert out.status == "aborted" and out.trip is not None
    recs = attempts_records(out.path)
    assert [r["when"] for r in recs] == [
        "before the run",
        "after the trip",
        "at the end of the run",
    ]
    after = {a["part"]: a for a in recs[1]["attempts"]}
    assert after["generator"]["ok"] and not after["amplifier"]["ok"]
    assert "no reply" in after["amplifier"]["error"]


def test_the_session_gives_every_attempt_as_one_frame(tmp_path):
    _, _, out = run_fake(tmp_path)
    with S.open(out.path) as s:
        df = s.safe_state_attempts
    assert list(df["when"]) == ["before the run"] * 2 + ["at the end of the run"] * 2
    assert set(df["part"]) == {"generator", "amplifier"} and df["ok"].all()
    assert df.attrs["units"]["t_end_ms"] == "ms"


def test_the_acquisition_line_says_how_many_slots_were_skipped():
    """One skipped SYNC slot of 3127 is said as such (it once read '3126 of 3127 sent (100.0 %)')."""
    from types import SimpleNamespace

    from rig.run.records import acquisition_event

    stats = {"can_sync_sent": 3126, "can_sync_skipped": 1, "can_missing": 0}
    rig = SimpleNamespace(acquisition_stats=lambda: stats)
    events: list[tuple[str, str]] = []
    s = SimpleNamespace(event=lambda kind, msg, t_s: events.append((kind, msg)))
    lines: list[str] = []
    acquisition_event(rig, s, 1.0, lines.append)  # type: ignore[arg-type]
    assert lines == [
        "warning: acquisition fell behind: 1 of 3127 CAN SYNC slots skipped (0.032 %), 0 sensor "
        "samples missing (flagged invalid); this machine is short of CPU for the rig"
    ]
    assert events[0][0] == "acquisition"
