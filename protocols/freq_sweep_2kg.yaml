# Paper Fig 6: flow rate versus drive frequency under a 2 kg load, 6 Vpp (bias 3 V).
# 2 accumulator pressures x 16 frequencies (25-400 Hz) = 32 steps.
name: freq_sweep_2kg
description: "Frequency sweep 25-400 Hz under 2 kg, 6 Vpp (bias 3 V), accumulator 0.4 and 0.6 MPa (Fig 6)"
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
  load_kg: 2
  settle_s: 0.4                # from the set-point change: the 0.1 s ramp, then 0.3 s of settling
  measure_s: 0.5
  ramp_s: 0.1

sweeps:
  - axis: accumulator_mpa
    values: [0.4, 0.6]
    inner:
      axis: frequency_hz
      values: {start: 25, stop: 400, step: 25}
