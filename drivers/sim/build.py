"""Builds the simulated rig's far side from a rig file: the plant and a simulated instrument at
the end of each transport (signal generator and amplifier on pseudo-terminals, the flow meter's
Modbus server on a pseudo-terminal, the five CAN sensors on a CANopen network).

One function, used in two places: in the rig's own process on a virtual clock (`--fast`, where
the clock's holds tie everything to one process) and in the simulated rig's own process in real
time (drivers/sim/host.py), so that the instruments' threads and the plant do not share the
acquisition process's GIL — as real instruments do not.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Any


@dataclass
class Simulation:
    plant: Any
    instruments: dict[str, Any]        # generator, amplifier, flowmeter, can
    ports: dict[str, str]              # generator / amplifier / flowmeter -> the pty path to open

    def plant_at(self, t: float):
        return self.instruments["can"].plant_at(t)


def build(config, clock, log, stack: contextlib.ExitStack, *, rig_path: str = "<rig>",
          can_bus=None) -> Simulation:
    """Build and start the simulation; everything it opens is closed by `stack`.
    can_bus: the python-can bus for the simulated CAN nodes (default: the rig's virtual channel).
    Raises ValueError (with the rig file's name) for bad simulation parameters."""
    from model import ParameterError, load_params
    from .amplifier_sim import SimAmplifier
    from .can_sim import CanSimulation, Sensing
    from .flowmeter_sim import SimFlowMeter
    from .plant import Plant
    from .pty import PtyPort
    from .siggen_sim import SimSignalGenerator
    c, s = config, config.simulation
    try:
        params = load_params(s.params, tuple(s.set))
    except ParameterError as e:
        raise ValueError(f"{rig_path}: simulation parameters: {e}") from None
    plant = Plant(params, clock=clock, seed=s.seed, accumulator_pa=s.accumulator_mpa * 1e6,
                  load_kg=s.load_kg)
    stack.callback(plant.stop)
    gen = SimSignalGenerator(plant)
    amp = SimAmplifier(plant, clock, seed=s.seed + 1, current_noise_a=s.current_noise_a)
    flow = SimFlowMeter(plant, clock, device_id=c.flowmeter.device_id,
                        word_order=c.flowmeter.word_order, seed=s.seed + 2,
                        noise_lpm=s.flow_noise_lpm)
    gen_port = stack.enter_context(PtyPort(gen, name="siggen"))
    amp_port = stack.enter_context(PtyPort(amp, name="amplifier"))
    stack.enter_context(flow)
    q = 100.0                                        # Pa: a 16-bit-class transducer's step
    sensing = {ch: Sensing(sigma=s.pressure_noise_pa, quantum=q) for ch in ("p_ch", "p_h", "p_l", "p_acc")}
    sensing["x_L"] = Sensing(sigma=s.position_noise_m)
    cansim = CanSimulation(plant, log, clock, channel=c.can.channel, bitrate=c.can.bitrate,
                           pressure_nodes=dict(c.pressure.nodes), position_node=c.position.node_id,
                           sensing=sensing, seed=s.seed + 3, heartbeat_ms=c.can.heartbeat_ms,
                           bus=can_bus)
    stack.callback(cansim.close)
    cansim.boot()
    return Simulation(plant, {"generator": gen, "amplifier": amp, "flowmeter": flow, "can": cansim},
                      {"generator": gen_port.path, "amplifier": amp_port.path, "flowmeter": flow.path})
