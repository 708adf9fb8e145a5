# Accumulator sweep: flow rate versus the accumulator's pre-charge at 225 Hz, 6 Vpp, bias 3 V,
# free load. 7 steps, each a recharge of the accumulator (an operator prompt on a real rig).
# The model (rig model sweep --frequency 225 --vpp 6 --bias 3 --accumulator 0.2:0.8:0.1,
# nominal parameters) expects the flow to fall slowly as the pre-charge rises — a stiffer
# low-pressure side fills the pumping chamber less each cycle — 1.30, 1.29, 1.27, 1.24, 1.20,
# 1.16, 1.14 L/min at 0.2 ... 0.8 MPa, while the high-pressure peak rises with it
# (0.46 ... 1.17 MPa).
name: accumulator_sweep
description: "Accumulator pre-charge sweep 0.2-0.8 MPa at 225 Hz, 6 Vpp, bias 3 V, free load (model: flow 1.30 -> 1.14 L/min)"
operator: ""

limits:
  max_pressure_mpa: 4.0      # anywhere in the circuit
  max_coil_current_a: 5.0
  max_vpp_v: 8.0
  min_frequency_hz: 1.0
  max_frequency_hz: 450.0
  max_load_kg: 18.0

defaults:
  frequency_hz: 225
  vpp_v: 6
  bias_v: 3
  load_kg: 0
  settle_s: 0.4                # from the set-point change: the 0.1 s ramp, then 0.3 s of settling
  measure_s: 0.5
  ramp_s: 0.1

sweeps:
  - axis: accumulator_mpa
    values: {start: 0.2, stop: 0.8, step: 0.1}
