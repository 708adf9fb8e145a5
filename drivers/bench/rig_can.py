"""The rig's CAN pieces: the sensors of the rig file on the network, the SYNC bus's filter, python-
can's loggers quieted, an instrument opened with one-line errors."""

from __future__ import annotations

from typing import TYPE_CHECKING

from drivers.bench.rigfile import RigConfig
from drivers.core.errors import InstrumentError

if TYPE_CHECKING:
    pass


#: python-can filters that pass no frame of a CANopen (11-bit) network: extended frames only
NOTHING_FILTER: list[dict] = [{"can_id": 0, "can_mask": 0, "extended": True}]


def _quiet_python_can() -> None:
    """Quiet python-can's loggers of pcan and kvaser (the start of Rig._open_can)."""
    import logging

    # python-can warns that, without the `uptime` package, pcan stamps are relative to the
    # boot (the rig's time base already handles it: CanBus.resolved_timebase), and that
    # kvaser's canlib is absent (_open_can's one-line error says so): noise beside that line
    for name in ("can.pcan", "can.kvaser"):
        logging.getLogger(name).setLevel(logging.ERROR)


def _opened(instrument: str, port: str, open_fn):
    """Open an instrument's port; a port that is absent, busy or refused is one clear error
    naming the instrument, the port and what the system said (no traceback)."""
    import serial

    try:
        return open_fn()
    except (serial.SerialException, OSError, ValueError) as e:
        raise InstrumentError(instrument, f"open {port}", f"cannot open the port: {e}") from None


def can_sensors(net, config: RigConfig) -> list:
    """The rig file's CAN sensors on `net`, with their per-channel calibration and options."""
    from drivers.canopen.current_monitor import CurrentMonitor
    from drivers.canopen.position import PositionSensor
    from drivers.canopen.pressure import PressureTransducer
    from drivers.canopen.sensor_types import Calibration

    c = config
    cal = {ch: Calibration(scale=v.scale, offset=v.offset) for ch, v in c.calibration.items()}

    def opts(channels: tuple[str, ...]) -> dict:
        first = c.channels.get(channels[0])
        stuck = [
            n
            for ch in channels
            if ch in c.channels and (n := c.channels[ch].stuck_frames) is not None
        ]
        return dict(
            heartbeat_ms=c.can.heartbeat_ms,
            stuck_limit=min(stuck) if stuck else None,
            emcy_policy=first.emcy if first is not None else "flag",
            calibration={ch: cal[ch] for ch in channels if ch in cal},
            od=c.eds.get(channels[0]),
        )

    sensors: list = [
        PressureTransducer(
            net,
            nid,
            ch,
            remap=c.pressure.remap.get(ch, "none"),
            range_pa=c.range_pa_of(ch),
            **opts((ch,)),
        )
        for ch, nid in c.pressure.nodes.items()
    ]
    sensors.append(PositionSensor(net, c.position.node_id, ("x_L", "v_L"), **opts(("x_L", "v_L"))))
    m = c.current_monitor
    if m is not None:
        sensors.append(
            CurrentMonitor(
                net,
                m.node_id,
                ("i_coil", "u_coil"),
                inputs=m.inputs,
                volts_per_count=m.volts_per_count,
                amps_per_volt=m.amps_per_volt,
                volts_per_volt=m.volts_per_volt,
                **opts(("i_coil", "u_coil")),
            )
        )
    return sensors
