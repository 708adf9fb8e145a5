"""What the open rig reports: its acquisition counters, its instruments and their description, its
status line by line."""

from __future__ import annotations

import contextlib
import math
from typing import TYPE_CHECKING, cast

from drivers.bench.status import (
    AmplifierStatus,
    CanNodeStatus,
    CanStatus,
    FlowmeterStatus,
    GeneratorStatus,
    RigStatus,
)
from drivers.core.instrument import Instrument, Row

if TYPE_CHECKING:
    import threading

    from drivers.amplifier.driver import Amplifier
    from drivers.bench.rigfile import RigConfig
    from drivers.bench.riglike import AcquisitionStats
    from drivers.canopen.master import CanMaster
    from drivers.flowmeter.driver import FlowMeter
    from drivers.siggen.driver import SignalGenerator


class RigReporter:
    """What the open rig reports, a part the rig (drivers/bench/rig.py) owns once its instruments
    are open: given them, the rig file, the rig's acquisition counters, the lock that keeps the
    amplifier's poller off its port, and the identities connecting reads (filled in by then)."""

    def __init__(
        self,
        config: RigConfig,
        generator: SignalGenerator,
        amplifier: Amplifier,
        flowmeter: FlowMeter,
        can: CanMaster,
        *,
        stats: dict[str, int],
        amp_lock: threading.Lock,
        identities: dict[str, str],
    ) -> None:
        self.config = config
        self.generator, self.amplifier, self.flowmeter, self.can = (
            generator,
            amplifier,
            flowmeter,
            can,
        )
        self.stats, self._amp_lock, self._identities = stats, amp_lock, identities

    # ------------------------------------------------------------------ status
    def acquisition_stats(self) -> AcquisitionStats:
        """What acquisition delivered and lost so far (for the session's record)."""
        can = self.can.stats()
        sync = can["sync"]
        nodes = can["nodes"].values()
        # the SYNC as the bus carried it (whoever timed it: a BCM job, the kernel, our thread)
        return {
            "can_sync_sent": sync["received"],
            "can_sync_skipped": sync["skipped"] + sync["bus_slots_missed"],
            "can_sync_slots": sync["bus_slots"],
            "can_sync_on_time": sync["bus_on_time"],
            "can_sync_late_ms_hist": sync["bus_late_ms_hist"],
            "can_sync_producer_sent": sync["sent"],
            "can_reply_timeouts": sync["reply_timeouts"],
            "can_late_max_s": sync["late_max_s"],
            "can_sync_timer": sync["timer"],
            "can_timebase": sync["timebase"],
            "can_missing": sum(v["missing"] for v in nodes),
            "can_bad_frames": sum(v["bad_frames"] for v in nodes),
            "can_invalid": sum(v["invalid"] for v in nodes),
            "can_emcy": sum(v["emcy"] for v in nodes),
            "can_bus_load": can["bus_load"],
            "flow_polls": self.stats["flow_polls"],
            "flow_errors": self.stats["flow_errors"],
        }

    def instruments(self) -> dict[str, Instrument]:
        """Every instrument by name: generator, amplifier, flow meter, then the CAN sensors."""
        return {
            "generator": self.generator,
            "amplifier": self.amplifier,
            "flowmeter": self.flowmeter,
            # the master types its sensors by what it uses of them (SyncSensor); the rig built
            # them (rig_can.can_sensors), each a CanopenSensor, which is an Instrument
            **{s.name: cast("Instrument", s) for s in self.can.sensors},
        }

    def describe(self) -> dict[str, list[Row]]:
        """Each instrument's rows (name, value, units), by name: a loop over `instruments`
        (the amplifier's poller kept off its port meanwhile)."""
        out: dict[str, list[Row]] = {}
        for name, inst in self.instruments().items():
            with self._amp_lock if inst is self.amplifier else contextlib.nullcontext():
                out[name] = inst.describe()
        return out

    def status(self) -> RigStatus:
        """Identity, state and a few live readings with units (for `rig devices`)."""
        gen = self.generator.read_settings()
        with self._amp_lock:
            st = self.amplifier.read_state()
        flow = self.flowmeter.read()
        can = {s.name: s.read_now() for s in self.can.sensors}
        coil = can.get("i_coil", {})  # the monitor outputs, through the CiA 401 module
        return RigStatus(
            generator=GeneratorStatus(
                identity=self._identities["generator"],
                output_on=gen.output_on,
                function=gen.function,
                frequency_hz=gen.frequency_hz,
                vpp_v=gen.vpp_v,
                offset_v=gen.offset_v,
                load_ohm=gen.load_ohm,
            ),
            amplifier=AmplifierStatus(
                identity=self._identities["amplifier"],
                enabled=st.enabled,
                input=st.input,
                gain=self.config.amplifier.gain,
                faults=tuple(st.faults),
                temperature_c=float(st.temperature_c),
                current_a=coil.get("i_coil", math.nan),
                voltage_v=coil.get("u_coil", math.nan),
            ),
            flowmeter=FlowmeterStatus(
                identity=self._identities["flowmeter"],
                flow_lpm=flow.flow_lpm,
                total_l=flow.total_l,
                status=flow.status,
            ),
            can=CanStatus(
                bus_load=self.can.check_bus_load(),
                sync_hz=self.config.can.sync_hz,
                nodes={
                    f"0x{s.node_id:02X}": CanNodeStatus(
                        channels=tuple(c for c, _ in s.channels), readings=can[s.name]
                    )
                    for s in self.can.sensors
                },
            ),
        )
