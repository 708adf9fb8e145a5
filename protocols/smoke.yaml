# A quick check that the rig, the runner and the session file work: 3 steps, 0.9 s of measuring.
name: smoke
description: "Smoke test: 3 short steps at 200 Hz, 4 Vpp, free load, 0.4 MPa, then 2 kg"
operator: ""

limits:
  max_pressure_mpa: 4.0      # anywhere in the circuit
  max_coil_current_a: 5.0
  max_vpp_v: 8.0
  min_frequency_hz: 1.0
  max_frequency_hz: 450.0
  max_load_kg: 18.0

defaults:
  frequency_hz: 200
  vpp_v: 4
  accumulator_mpa: 0.4
  load_kg: 0
  settle_s: 0.25               # from the set-point change: the 0.05 s ramp, then 0.2 s
  measure_s: 0.3
  ramp_s: 0.05

sweeps:
  - axis: frequency_hz
    values: [150, 200]
  - axis: load_kg
    values: [2]
