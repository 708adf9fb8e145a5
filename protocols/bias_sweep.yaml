# Bias sweep: flow rate versus the drive's DC bias at 200 and 225 Hz, 6 Vpp, free load, 0.4 MPa.
# 2 frequencies x 8 biases = 16 steps. The bias stops at 3.25 V: with 6 Vpp the coil current's
# peak is ~0.76 A per volt of (bias + 3 V), so 3.5 V would reach the coil's 5 A limit.
# The model (rig model sweep --frequency F --vpp 6 --bias 1.5:3.25:0.25, nominal parameters)
# expects the flow to peak near 2.25-2.5 V, where the rod's magnetostriction is steepest:
#   200 Hz: 1.18 1.23 1.30 1.35 1.37 1.33 1.24 1.13 L/min
#   225 Hz: 1.25 1.32 1.40 1.46 1.45 1.38 1.27 1.15 L/min   at 1.5, 1.75 ... 3.25 V.
# Below 3 V (half the Vpp) the drive takes the coil current through zero in every cycle.
name: bias_sweep
description: "Bias sweep 1.5-3.25 V at 200 and 225 Hz, 6 Vpp, free load, 0.4 MPa (model: flow peaks at 2.25-2.5 V, 1.37 / 1.46 L/min)"
operator: ""

limits:
  max_pressure_mpa: 4.0      # anywhere in the circuit
  max_coil_current_a: 5.0
  max_vpp_v: 8.0
  min_frequency_hz: 1.0
  max_frequency_hz: 450.0
  max_load_kg: 18.0

defaults:
  vpp_v: 6
  accumulator_mpa: 0.4
  load_kg: 0
  settle_s: 0.4                # from the set-point change: the 0.1 s ramp, then 0.3 s of settling
  measure_s: 0.5
  ramp_s: 0.1

sweeps:
  - axis: frequency_hz
    values: [200, 225]
    inner:
      axis: bias_v
      values: {start: 1.5, stop: 3.25, step: 0.25}
