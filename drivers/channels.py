"""The rig's channels, defined once: name -> SI units, group, source, the model signal it is held
against and how. The rig file, the drivers, the session, the twin, the stream and the reports read
this table; nothing else lists channels.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ChannelSpec:
    name: str
    units: str  # SI, as stored in the session (HDF5 `units`)
    group: str  # pressure, position, velocity, coil, flow, volume
    source: str  # "can" (SYNC-sampled sensors) or "flow" (the polled flow meter)
    model_signal: str | None  # the model's signal it is compared with (model.SIGNAL_UNITS)
    relative: bool = False  # compared as a displacement from the start of the step's drive
    description: str = ""


CHANNELS: dict[str, ChannelSpec] = {
    c.name: c
    for c in (
        ChannelSpec(
            "p_ch", "Pa", "pressure", "can", "p_ch", description="pumping chamber pressure (gauge)"
        ),
        ChannelSpec(
            "p_h", "Pa", "pressure", "can", "p_h", description="high-pressure line (gauge)"
        ),
        ChannelSpec("p_l", "Pa", "pressure", "can", "p_l", description="low-pressure line (gauge)"),
        ChannelSpec("p_acc", "Pa", "pressure", "can", "p_acc", description="accumulator (gauge)"),
        ChannelSpec(
            "x_L", "m", "position", "can", "x_L", relative=True, description="load piston position"
        ),
        ChannelSpec("v_L", "m/s", "velocity", "can", "v_L", description="load piston velocity"),
        ChannelSpec(
            "i_coil", "A", "coil", "can", "i", description="coil current (amplifier monitor)"
        ),
        ChannelSpec(
            "u_coil", "V", "coil", "can", None, description="coil voltage (amplifier monitor)"
        ),
        ChannelSpec("flow", "m^3/s", "flow", "flow", "flow", description="flow meter volume flow"),
        ChannelSpec("volume", "m^3", "volume", "flow", None, description="flow meter totalizer"),
    )
}

#: name -> SI units, per source and in all
CAN_CHANNELS: dict[str, str] = {n: c.units for n, c in CHANNELS.items() if c.source == "can"}
FLOW_CHANNELS: dict[str, str] = {n: c.units for n, c in CHANNELS.items() if c.source == "flow"}
CHANNEL_UNITS: dict[str, str] = {n: c.units for n, c in CHANNELS.items()}
#: measured channel -> the model signal it is held against (the twin's and the reports' residuals)
MODEL_SIGNAL: dict[str, str] = {n: c.model_signal for n, c in CHANNELS.items() if c.model_signal}
#: measured channels compared as a displacement from the step's start
RELATIVE: frozenset[str] = frozenset(n for n, c in CHANNELS.items() if c.relative)
#: name -> group (the stream's and the reports' panels)
GROUP: dict[str, str] = {n: c.group for n, c in CHANNELS.items()}
PRESSURES: tuple[str, ...] = tuple(n for n, c in CHANNELS.items() if c.group == "pressure")
