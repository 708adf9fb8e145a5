"""Builds the simulated rig's far side from a rig file: the plant and a simulated instrument at
the end of each transport (signal generator and amplifier on pseudo-terminals, the flow meter's
Modbus server on a pseudo-terminal, the CAN products on the simulated bus).

One function, used in three places: in the rig's own process on a virtual clock (`--fast`, where
the clock's holds tie everything to one process), in the simulated rig's own process in real time
(drivers/bench/simhost.py), and by `rig sim serve`.

The CAN nodes sample the plant at the rig time of the SYNC frame they answer: in real time the
frame's bus stamp (host wall clock) mapped to the rig clock, which every process of the machine
shares; on a virtual clock the clock's reading at the frame's bus stamp (`VirtualClock.at_wall`:
the master holds the clock at the SYNC's time until every node has answered, but only for its
reply timeout; a node a busy machine stalled longer still samples at its SYNC's time).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from drivers.core.pycan import import_python_can

if TYPE_CHECKING:
    from drivers.core.clock import RigClock

    from drivers.bench.faults import FaultSchedule
    from drivers.canopen.sim.hub import CanHub
    from drivers.canopen.sim.hub_bus import HubBus
    from drivers.simkit.plant import Plant
    import can

import_python_can()  # before the simulated nodes import python-can: without asammdf's import


@dataclass
class Simulation:
    plant: "Plant"
    instruments: dict[str, object]  # generator, amplifier, flowmeter, can (the CAN node set)
    ports: dict[str, str]  # generator / amplifier / flowmeter -> the pty path to open
    hub: "CanHub"  # the simulated CAN bus
    faults: "FaultSchedule"  # the rig file's fault schedule (also instruments["faults"])
    #: a listening bus() delivers inline (on a virtual clock: the clock's lock-step ties every
    #: thread to this process; a SYNC's replies reach the master in the SYNC's own thread)
    inline_buses: bool = False

    def plant_at(self, t: float) -> dict[str, float]:
        """The plant's true values at rig time t (the CAN master's before_sync in --fast: the
        plant reaches t_k before SYNC k goes out)."""
        return self.plant.sample(t)

    def bus(self, name: str, *, listen: bool = True) -> "HubBus":
        """An in-process python-can bus on the simulated CAN bus (listen=False: it only sends;
        a listening one is inline if `inline_buses`: drivers/canopen/sim/hub_bus.py)."""
        from drivers.canopen.sim.hub_bus import HubBus

        return HubBus(self.hub, name, listen=listen, inline=listen and self.inline_buses)


def frame_rig_time(clock: "RigClock") -> Callable[[can.Message], float]:
    """Rig time of a frame on the simulated bus (see the module docstring)."""
    if clock.virtual:
        return lambda msg: clock.at_wall(msg.timestamp)
    offset = clock.wall_offset()  # once: the master maps the same stamps the same way
    return lambda msg: msg.timestamp + offset


#: plant key -> the channel whose budget its simulated sensor's error is drawn from
_BUDGET_OF = {
    "p_ch": "p_ch", "p_h": "p_h", "p_l": "p_l", "p_acc": "p_acc", "x_L": "x_L", "v_L": "v_L",
    "i": "i_coil", "U": "u_coil", "flow": "flow",
}  # fmt: skip


def sensor_errors(config) -> dict[str, tuple[float, float]]:
    """Each simulated sensor's own error, plant key -> (gain, offset SI): with
    `simulation.sensor_errors: budget`, one draw (seeded by simulation.seed) of every component
    of its channel's budget (drivers.bench.calibration; a % of reading one into the gain, the
    others into the offset, at the reading's scale: the budget's span), the resolution left to
    the simulated product's own rounding; (1, 0) each otherwise."""
    from drivers.bench.calibration import channel_budget
    from drivers.uncertainty import READING, draw

    out = {k: (1.0, 0.0) for k in _BUDGET_OF}
    if config.simulation.sensor_errors != "budget":
        return out
    for n, (key, ch) in enumerate(_BUDGET_OF.items()):
        rng = np.random.default_rng([config.simulation.seed, 28, n])
        b = channel_budget(config, ch)
        gain, offset = 1.0, 0.0
        for comp in b.components:
            if comp.name == "resolution":
                continue
            if comp.unit == READING:
                gain += float(draw(comp, 1.0, b.span, rng, 1)[0])
            else:
                offset += float(draw(comp, 0.0, b.span, rng, 1)[0])
        out[key] = (gain, offset)
    return out


def sensings(config) -> dict:
    """The CAN sensors' imperfections by plant key (drivers.canopen.sim.products.Sensing): the
    simulation's noise, a pressure transmitter's 100 Pa step, the errors of sensor_errors."""
    from drivers.canopen.sim.products import Sensing

    s, err = config.simulation, sensor_errors(config)
    q = 100.0  # Pa: a 16-bit-class transducer's step
    noise = {ch: (s.pressure_noise_pa, q) for ch in ("p_ch", "p_h", "p_l", "p_acc")}
    noise.update(x_L=(s.position_noise_m, 0.0), i=(s.current_noise_a, 0.0))
    return {
        k: Sensing(sigma=sig, quantum=qq, gain=err[k][0], offset=err[k][1])
        for k, (sig, qq) in noise.items()
    }


def build(
    config, clock: "RigClock", stack: contextlib.ExitStack, *, rig_path: str = "<rig>"
) -> Simulation:
    """Build and start the simulation; everything it opens is closed by `stack`.
    Raises ValueError (with the rig file's name) for bad simulation parameters."""
    from model import ParameterError, load_params
    from drivers.amplifier.sim import SimAmplifier
    from drivers.bench.faults import FaultSchedule
    from drivers.canopen.sim.rig_nodes import build_rig_nodes
    from drivers.canopen.sim.hub import CanHub
    from drivers.simkit.plant import Plant
    from drivers.simkit.pty import PtyPort
    from drivers.siggen.sim import SimSignalGenerator

    c, s = config, config.simulation
    try:
        params = load_params(s.params, tuple(s.set))
    except ParameterError as e:
        raise ValueError(f"{rig_path}: simulation parameters: {e}") from None
    # real time: 10 ms chunks, so that an input change (which recomputes from its chunk's start,
    # ~0.6 ms of model for 10 ms) holds the plant's readers, the CAN nodes among them, for less
    # than a SYNC period; 5 ms chunks cost the simulated rig's process ~0.06 core more
    plant = Plant(
        params,
        clock=clock,
        seed=s.seed,
        accumulator_pa=s.accumulator_mpa * 1e6,
        load_kg=s.load_kg,
        ends_m=_ends(config),
        **({} if clock.virtual else {"chunk_s": 0.01}),
    )
    stack.callback(plant.stop)
    gen = SimSignalGenerator(plant)
    # the amplifier's input relay loads the generator's 50 Ohm source (INSTRUMENTS.md §1-§2)
    amp = SimAmplifier(
        plant,
        clock,
        seed=s.seed + 1,
        current_noise_a=s.current_noise_a,
        gain=c.amplifier.gain,
        address=min(c.amplifier.address, 99),
        interlock_on_means=c.amplifier.interlock_on_means,  # the bench's amplifier, as the file says
        on_input_change=gen.set_input_ohm,
    )
    gen.set_input_ohm(amp.input_ohm)
    flow = _flowmeter(config, plant, clock)
    gen_port = stack.enter_context(PtyPort(gen, name="siggen"))
    amp_port = stack.enter_context(PtyPort(amp, name="amplifier"))
    stack.enter_context(flow)
    hub = CanHub(name=str(c.can.channel))
    stack.callback(hub.close)
    sensing = sensings(config)
    nodes = {**dict(c.pressure.nodes), "x_L": c.position.node_id}
    if c.current_monitor is not None:
        nodes["i_coil"] = c.current_monitor.node_id
    cannodes = build_rig_nodes(
        hub, plant.sample, frame_rig_time(clock), nodes=nodes, seed=s.seed + 3, sensing=sensing
    )
    stack.callback(cannodes.close)
    cannodes.start()
    faults = FaultSchedule(
        s.faults,
        {
            "plant": plant,
            "generator": gen,
            "amplifier": amp,
            "flowmeter": flow,
            **{k: cannodes[k] for k in nodes},
        },
        clock,
    )
    stack.callback(faults.stop)  # (started by its user: the rig when it starts acquiring)
    return Simulation(
        plant,
        {"generator": gen, "amplifier": amp, "flowmeter": flow, "can": cannodes, "faults": faults},
        {"generator": gen_port.path, "amplifier": amp_port.path, "flowmeter": flow.path},
        hub,
        faults,
        clock.virtual,  # inline_buses
    )


def _flowmeter(config, plant, clock: "RigClock"):
    """The simulated flow meter of the rig file (part of `build`)."""
    from drivers.flowmeter.sim import SimFlowMeter

    c, s = config, config.simulation
    from drivers.flowmeter.registers import PRESETS

    fm = c.flowmeter
    errors = sensor_errors(config)
    flow = SimFlowMeter(
        plant,
        clock,
        device_id=fm.device_id,
        byte_order=fm.byte_order,
        register_map=PRESETS[fm.preset],
        baudrate=fm.baudrate,
        parity=fm.parity,
        seed=s.seed + 2,
        noise_lpm=s.flow_noise_lpm,
        gain=errors["flow"][0],
        offset_lpm=errors["flow"][1] * 60e3,  # m^3/s -> L/min
        reply_delay_s=s.flowmeter.reply_delay_ms / 1e3,
        direct_access_s=(
            s.flowmeter.direct_access_ms[0] / 1e3,
            s.flowmeter.direct_access_ms[1] / 1e3,
        ),
        scan_access_s=(s.flowmeter.scan_access_ms[0] / 1e3, s.flowmeter.scan_access_ms[1] / 1e3),
    )
    return flow


def _ends(config) -> tuple[float, float]:
    """The cylinder's end stops of the rig file (drivers/bench/stroke.py)."""
    from drivers.bench.stroke import travel_of

    tr = travel_of(config)
    return tr.low_end_m, tr.high_end_m
