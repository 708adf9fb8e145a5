# Paper Fig 3: flow rate versus drive frequency under free load.
# 2 accumulator pressures x 4 drive amplitudes x 16 frequencies (25-400 Hz) = 128 steps.
# (The paper's curves start at 0 Hz, where the flow is zero by definition: the sweep starts at
# the first point that moves oil.)
name: freq_sweep_free
description: "Frequency sweep 25-400 Hz, free load, 3/4/5/6 Vpp (bias Vpp/2), accumulator 0.4 and 0.6 MPa (Fig 3)"
operator: ""

limits:
  max_pressure_mpa: 4.0      # anywhere in the circuit
  max_coil_current_a: 5.0
  max_vpp_v: 8.0
  min_frequency_hz: 1.0
  max_frequency_hz: 450.0
  max_load_kg: 18.0

defaults:
  load_kg: 0
  settle_s: 0.4                # from the set-point change: the 0.1 s ramp, then 0.3 s of settling
  measure_s: 0.5
  ramp_s: 0.1

sweeps:
  - axis: accumulator_mpa
    values: [0.4, 0.6]
    inner:
      axis: vpp_v
      values: [3, 4, 5, 6]
      inner:
        axis: frequency_hz
        values: {start: 25, stop: 400, step: 25}
