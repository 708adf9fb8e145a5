"""The fault schedule's vocabulary (drivers.bench.rigfile.SIM_FAULTS) onto each simulator's own
methods, through its typed `inject_scheduled` (drivers/bench/faults.py: FaultTarget): every
instrument/fault pair pinned to the call it makes, on a stand-in that records calls (no
simulator is built: tests/rig/run/test_fault_schedule.py carries them out on a built one)."""

from __future__ import annotations

import pytest

from drivers.amplifier.sim import SimAmplifier
from drivers.bench.faults import apply
from drivers.bench.rigfile_sim import CAN_FAULTS, SIM_FAULTS
from drivers.canopen.sim.cia301 import Node
from drivers.flowmeter.sim import SimFlowMeter
from drivers.siggen.sim import SimSignalGenerator
from drivers.simkit.plant import Plant


class Spy:
    def __init__(self, cls: type) -> None:
        self.cls = cls
        self.calls: list[tuple] = []

    def inject_scheduled(self, fault, value):
        return self.cls.inject_scheduled(self, fault, value)

    def __getattr__(self, name):
        return lambda *a: self.calls.append((name, *a))


AMP = {
    "over_temperature": ("inject_fault", "over_temperature"),
    "short_circuit": ("inject_fault", "short_circuit"),
    "overcurrent_pos": ("inject_fault", "overcurrent_pos"),
    "overcurrent_neg": ("inject_fault", "overcurrent_neg"),
    "hardware_failure": ("inject_fault", "hardware_failure"),
    "interlock": ("inject_fault", "interlock"),
    "interlock_closed": ("close_interlock",),
    "clear": ("clear_faults",),
    "drop_replies": ("drop_replies", 3),
    "corrupt_reply": ("corrupt_next_reply", "command"),
}
GEN = {"error": ("inject_error", 3, "Scheduled fault"), "drop_replies": ("drop_replies", 3)}
FLOW = {
    "sensor_fault": ("set_sensor_fault", True),
    "sensor_ok": ("set_sensor_fault", False),
    "exception": ("inject_exception", 3, 1),
    "drop_replies": ("drop_replies", 3),
    "corrupt_reply": ("corrupt_next_reply",),
}
CAN = {
    "silent": ("silence",),
    "resume": ("resume",),
    "stuck": ("stick",),
    "bad_frames": ("bad_frames", 3),
    "emcy": ("set_error", "scheduled 0x0003", 3, 0x01),
}
PLANT = {
    f"pressure_offset_{c}": ("inject_pressure_offset", c, 3.0)
    for c in ("p_ch", "p_h", "p_l", "p_acc")
}
CLASSES = {"amplifier": SimAmplifier, "generator": SimSignalGenerator, "flowmeter": SimFlowMeter,
           "plant": Plant}  # fmt: skip
EXPECTED = {"amplifier": AMP, "generator": GEN, "flowmeter": FLOW, "plant": PLANT}

PAIRS = [(inst, fault) for inst, kinds in SIM_FAULTS.items() for fault in kinds]


def test_every_pair_of_the_vocabulary_is_pinned_here():
    for inst, kinds in SIM_FAULTS.items():
        assert set(kinds) == set(EXPECTED.get(inst, CAN)), inst
    assert set(CAN) == set(CAN_FAULTS)


@pytest.mark.parametrize("inst, fault", PAIRS, ids=[f"{i}.{f}" for i, f in PAIRS])
def test_a_scheduled_fault_makes_its_simulators_call(inst, fault):
    spy = Spy(CLASSES.get(inst, Node))
    needs = SIM_FAULTS[inst][fault]
    apply({inst: spy}, inst, fault, 3.0 if needs is not None else None)
    assert spy.calls == [EXPECTED.get(inst, CAN)[fault]]


@pytest.mark.parametrize("cls, fault", [(SimAmplifier, "drop_replies"), (Node, "emcy"),
                                        (SimFlowMeter, "exception"), (Plant, "pressure_offset_p_h")])  # fmt: skip
def test_a_fault_that_needs_a_value_says_so_without_one(cls, fault):
    with pytest.raises(ValueError, match="needs a value"):
        cls.inject_scheduled(Spy(cls), fault, None)


def test_on_a_virtual_clock_each_fault_lands_at_its_own_rig_time():
    """The schedule holds the virtual clock at each fault's time until it has fired: a clock
    driven on at once to 5 s (a busy machine that woke the schedule's thread late) still has
    every fault fired at its at_s, in order; before, both fired at 5 s."""
    import threading
    import time

    from drivers.bench.faults import FaultSchedule
    from drivers.bench.rigfile_sim import Fault
    from drivers.core.clock import VirtualClock

    clock = VirtualClock(hold_timeout_s=30.0)  # (a wall bound far beyond any stall: no pass)
    seen: list[tuple[str, float]] = []

    class Slow:
        def inject_scheduled(self, fault, value):
            time.sleep(0.05)  # the simulator takes its time; the clock must wait
            seen.append((fault, clock.now()))

    faults = [Fault(at_s=2.0, instrument="amplifier", fault="clear"),
              Fault(at_s=1.0, instrument="amplifier", fault="interlock")]  # fmt: skip
    sched = FaultSchedule(faults, {"amplifier": Slow()}, clock)
    sched.start(0.5)
    driver = threading.Thread(target=clock.advance_to, args=(5.0,))
    driver.start()
    driver.join(20.0)
    sched.stop()
    assert seen == [("interlock", 1.5), ("clear", 2.5)]
    assert [f[0] for f in sched.fired] == [1.5, 2.5] and clock.now() == 5.0
    assert clock.hold_timeouts == 0
