# Paper Fig 5: flow rate versus load at 250 Hz.
# 2 accumulator pressures x 9 loads x 2 drive amplitudes = 36 steps. The load is the middle axis
# and the drive amplitude the inner one, so the load mass is changed 9 times per accumulator
# charge rather than on every step.
name: sweep_250Hz
description: "Load sweep 0-16 kg at 250 Hz, 4 and 6 Vpp (bias Vpp/2), accumulator 0.4 and 0.6 MPa (Fig 5)"
operator: ""

limits:
  max_pressure_mpa: 4.0      # anywhere in the circuit
  max_coil_current_a: 5.0
  max_vpp_v: 8.0
  min_frequency_hz: 1.0
  max_frequency_hz: 450.0
  max_load_kg: 18.0

defaults:
  frequency_hz: 250
  settle_s: 0.4                # from the set-point change: the 0.1 s ramp, then 0.3 s of settling
  measure_s: 0.5
  ramp_s: 0.1

sweeps:
  - axis: accumulator_mpa
    values: [0.4, 0.6]
    inner:
      axis: load_kg
      values: {start: 0, stop: 16, step: 2}
      inner:
        axis: vpp_v
        values: [4, 6]
