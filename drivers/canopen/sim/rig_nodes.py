"""The rig's simulated CAN nodes: which product on which node-ID, built on one wire."""

from __future__ import annotations

import types
from collections.abc import Callable, Mapping

import can

from drivers.canopen.sim.cia301 import Node
from drivers.canopen.sim.esd_ai import EsdCbxAi420
from drivers.canopen.sim.nodeset import NodeSet
from drivers.canopen.sim.pressure_nodes import DanfossDSTP92C, WikaD209
from drivers.canopen.sim.products import Sensing
from drivers.canopen.sim.temposonics import TemposonicsE
from drivers.canopen.sim.wire import FrameSink, Hub, Wire

# ---------------------------------------------------------------------------- the rig's set
#: the simulated rig's node-IDs by name
#: the simulated rig's transmitters: -1..100 bar (both products come in 100 bar ranges), so a
#: pressure above any of the rig's trip limits (the built-in rig's is 6 MPa) is still measured [A]
RIG_PRESSURE_RANGE_PA = (-1e5, 100e5)


RIG_NODE_IDS: Mapping[str, int] = types.MappingProxyType(
    {"p_ch": 0x11, "p_h": 0x12, "p_l": 0x13, "p_acc": 0x14, "x_L": 0x20, "i_coil": 0x30}
)


#: channel imperfections of the simulated rig (SI units of each plant key) [A]
DEFAULT_SENSING: Mapping[str, Sensing] = types.MappingProxyType(
    {
        "p_ch": Sensing(sigma=200.0),
        "p_h": Sensing(sigma=200.0),
        "p_l": Sensing(sigma=200.0),
        "p_acc": Sensing(sigma=200.0),
        "x_L": Sensing(sigma=0.3e-6),
        "v_L": Sensing(sigma=1e-4),
        "i": Sensing(sigma=2e-3),
        "U": Sensing(sigma=5e-3),
    }
)


def build_rig_nodes(
    wire: Wire | Hub | Callable[[FrameSink], Wire],
    sampler: Callable[[float], Mapping[str, float]],
    rig_time: Callable[[can.Message], float],
    *,
    nodes: Mapping[str, int] = RIG_NODE_IDS,
    seed: int = 0,
    sensing: Mapping[str, Sensing] | None = None,
    current_monitor_v_per_a: float = 1.0,
    voltage_monitor_v_per_v: float = 0.1,
) -> NodeSet:
    """The built-in simulated rig's CAN nodes, all at factory defaults: two Danfoss DST P92C
    (p_ch, p_h), two WIKA D-20-9 (p_l, p_acc), one Temposonics E (x_L, v_L) and one esd
    CAN-CBX-AI420 (i_coil: coil current and voltage monitors). `wire`: as for `NodeSet` (a hub
    gets a port named "can-nodes"). `nodes`: node-ID per name (a name left out is not built).
    `sensing`: by plant key (p_ch p_h p_l p_acc x_L v_L i U); "i_coil" is taken for "i" when
    "i" is not given. Call `start()` on the result to power them on."""
    s = {**DEFAULT_SENSING, **(sensing or {})}
    if sensing and "i_coil" in sensing and "i" not in sensing:
        s["i"] = sensing["i_coil"]
    built: list[Node] = []
    for name in ("p_ch", "p_h"):
        if name in nodes:
            built.append(
                DanfossDSTP92C(
                    nodes[name],
                    name,
                    sensing=s.get(name, Sensing()),
                    seed=seed,
                    range_pa=RIG_PRESSURE_RANGE_PA,
                )
            )
    for name in ("p_l", "p_acc"):
        if name in nodes:
            built.append(
                WikaD209(
                    nodes[name],
                    name,
                    sensing=s.get(name, Sensing()),
                    seed=seed,
                    range_pa=RIG_PRESSURE_RANGE_PA,
                )
            )
    if "x_L" in nodes:
        built.append(TemposonicsE(nodes["x_L"], sensing=s, seed=seed))
    if "i_coil" in nodes:
        built.append(
            EsdCbxAi420(
                nodes["i_coil"],
                sensing=s,
                seed=seed,
                current_monitor_v_per_a=current_monitor_v_per_a,
                voltage_monitor_v_per_v=voltage_monitor_v_per_v,
            )
        )
    unknown = set(nodes) - set(RIG_NODE_IDS)
    if unknown:
        raise ValueError(f"unknown rig node names {sorted(unknown)}")
    return NodeSet(wire, built, sampler, rig_time)
