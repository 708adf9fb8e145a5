# MEHA model parameters (nominal set).
#
# Every entry: value, unit, source and the allowed range [min, max] (in the entry's own unit).
# Values are stored in the unit written beside them and converted to SI on loading.
# Source key: "Table 1" = the paper's Table 1, verbatim; "literature" = Terfenol-D or hydraulics
# handbooks; "assumed" = a plausible choice; "calibrated: <result>" = tuned to that result of the
# paper; "numerical" = a property of the numerical method, not of the rig.
# tol_pct (optional): the stated tolerance, +-% of the value (a rectangular bound), for the model
# flow's uncertainty U_model and E_n (rig/run/model_u.py, docs/uncertainty.md); given for the
# parameters calibrated against the paper's figures (the resolution that calibration was made to
# [A]); a parameter without it counts as exact. `rig fit`'s std_error replaces it.
# The starting point for everything not in Table 1 is ../shared/paper/STARTING_PARAMETERS.md.

table1:
  r_G:    {value: 6.4,    unit: mm,     range: [0.1, 100],  source: "Table 1 (GMM rod radius; R_G of eq 2)"}
  l_G:    {value: 80,     unit: mm,     range: [1, 1000],   source: "Table 1 (GMM rod length h_G; l_G of eq 2)"}
  mu_G:   {value: 5,      unit: "1",    range: [1, 1000],   source: "Table 1 (GMM rod relative permeability)"}
  mu0:    {value: 1.2566370614359173e-6, unit: H/m, range: [1.0e-6, 1.5e-6], source: "Table 1 (4 pi 1e-7)"}
  N:      {value: 1000,   unit: "1",    range: [1, 100000], source: "Table 1 (coil turns)"}
  E_G:    {value: 14,     unit: GPa,    range: [0.1, 1000], source: "Table 1 (GMM rod elasticity modulus)"}
  c_G:    {value: 1280,   unit: N s/m,  range: [0, 1.0e+6],  source: "Table 1 (GMM rod damping, 1.28e+3)"}
  m_G:    {value: 0.12,   unit: kg,     range: [0, 100],    source: "Table 1 (GMM rod mass)"}
  m_p:    {value: 0.042,  unit: kg,     range: [1.0e-4, 100], source: "Table 1 (pump piston mass)"}
  L_p:    {value: 0.5,    unit: mm,     range: [0.01, 100], source: "Table 1 (pump chamber height)"}
  r_ch:   {value: 23.4,   unit: mm,     range: [0.1, 1000], source: "Table 1 (pump chamber radius; A_p = pi r_ch^2)"}
  beta_f: {value: 1800,   unit: MPa,    range: [1, 1.0e+5],  source: "Table 1 (bulk modulus of oil without air)"}
  w:      {value: 0.0126, unit: m,      range: [1.0e-5, 10], source: "Table 1 (orifice area gradient, = pi x 4 mm)"}
  rho:    {value: 860,    unit: kg/m^3, range: [100, 5000], source: "Table 1 (fluid density)"}
  h_R:    {value: 0.15,   unit: mm,     range: [0.001, 10], source: "Table 1 (reed valve thickness; enters through m_R and k_R)"}

electromagnetic:
  K:      {value: 0.8,    unit: A/V,    range: [0, 100], tol_pct: 0.5,    source: "calibrated: flow level at 225 Hz (amplifier static gain, eq 1)"}
  fn_amp: {value: 280,    unit: Hz,     range: [1, 1.0e+6], tol_pct: 0.5,  source: "calibrated: single free-load flow peak at 225 Hz, Fig 3 (omega_n / 2 pi, eq 1; STARTING_PARAMETERS had 290)"}
  zeta:   {value: 0.7,    unit: "1",    range: [0.01, 10],  source: "assumed (amplifier + coil damping ratio, eq 1)"}
  T_lead: {value: 0.000106103, unit: s, range: [0, 1],      source: "assumed (RC lead time constant of eq 1; the paper calls it a corner frequency, ERRATA)"}
  k_f:    {value: 1.2,    unit: "1",    range: [0.1, 100],  source: "assumed (flux leakage coefficient, eq 2)"}
  rho_G:  {value: 6.0e-7, unit: Ohm m,  range: [1.0e-9, 1], source: "literature (Terfenol-D resistivity ~60 uOhm cm; rho_G of eq 2 per ERRATA)"}
  k_L:    {value: 1,      unit: "1",    range: [0.001, 1000], source: "assumed (resistivity correction, solid rod, eq 2)"}
  Ms:     {value: 765000, unit: A/m,    range: [1, 1.0e+8],  source: "literature (Terfenol-D saturation magnetisation)"}
  a_JA:   {value: 8000,   unit: A/m,    range: [1, 1.0e+7],  source: "assumed (J-A anhysteretic shape a; Terfenol-D range 7e+3-2e+4 A/m)"}
  k_JA:   {value: 4000,   unit: A/m,    range: [1, 1.0e+7],  source: "literature range (J-A pinning constant k)"}
  alpha:  {value: 0.01,   unit: "1",    range: [0, 1],      source: "assumed (J-A mean field; alpha Ms/(3a) < 1)"}
  c_JA:   {value: 0.2,    unit: "1",    range: [0, 0.999],  source: "literature range (J-A reversibility c)"}

magnetoelastic:
  lam_s:   {value: 0.0012, unit: "1",   range: [0, 0.01], tol_pct: 0.5,   source: "calibrated: free-load flow level (saturation magnetostriction)"}
  sig0:    {value: 1.0,    unit: MPa,   range: [0, 1000],   source: "assumed (spring pre-stress on the rod)"}
  sig_opt: {value: 10,     unit: MPa,   range: [0.001, 1000], source: "literature range (optimal pre-stress, eq 5)"}
  sig_max: {value: 100,    unit: MPa,   range: [0.001, 10000], source: "assumed (maximal pre-stress, eq 5)"}
  c_p:     {value: 100,    unit: N s/m, range: [0, 1.0e+6],  source: "assumed (piston damping, eq 7)"}
  k_d:     {value: 2.0e+6,  unit: N/m,   range: [0, 1.0e+10], source: "assumed (metal diaphragm stiffness, eq 7)"}
  k_s:     {value: 1.0e+6,  unit: N/m,   range: [0, 1.0e+10], source: "assumed (preload spring stiffness, eq 7)"}

hydraulic:
  mu_f:    {value: 0.02,   unit: Pa s,  range: [1.0e-5, 10], source: "assumed (~23 cSt hydraulic oil)"}
  dV_air:  {value: 0.005,  unit: "1",   range: [0, 0.999999], source: "assumed (entrained air fraction at p_atm, delta of eq 18)"}
  p_atm:   {value: 0.101325, unit: MPa, range: [0.05, 0.2], source: "standard atmosphere (gauge -> absolute)"}
  p_min:   {value: 2000,   unit: Pa,    range: [1, 1.0e+6],  source: "numerical (absolute-pressure floor in eq 18, which goes negative at low pressure)"}
  c_d:     {value: 0.62,   unit: "1",   range: [0.01, 1],   source: "literature (sharp-edged orifice discharge coefficient)"}
  A_port:  {value: 1.25664e-05, unit: m^2, range: [1.0e-9, 1.0e-2], source: "assumed (4 mm port, consistent with w; caps the curtain area w x_R)"}
  A_R:     {value: 1.25664e-05, unit: m^2, range: [1.0e-9, 1.0e-2], source: "assumed (fluid pressure area on each reed, A_Ra = A_Rb)"}
  m_R:     {value: 3.0e-5, unit: kg,    range: [1.0e-9, 1],  source: "assumed (0.15 mm steel reed plus added fluid mass; m_Ri = m_Ro)"}
  k_R:     {value: 6000,   unit: N/m,   range: [1, 1.0e+9],  source: "assumed (reed stiffness, f_n ~2.2 kHz with m_R; k_Ri = k_Ro)"}
  c_R:     {value: 0.3,    unit: N s/m, range: [0, 1000], tol_pct: 5,   source: "calibrated: no second flow maximum near 275 Hz, Fig 3 (reed damping incl. squeeze film, zeta ~0.35; c_Ri = c_Ro; STARTING_PARAMETERS had 0.15)"}
  k_seat:  {value: 1.0e+6,  unit: N/m,   range: [1, 1.0e+10], source: "assumed (penalty stiffness of the reed seat contact)"}
  c_seat:  {value: 10,     unit: N s/m, range: [0, 1.0e+6],  source: "assumed (damping of the reed seat contact)"}
  p_tr:    {value: 2000,   unit: Pa,    range: [1, 1.0e+6],  source: "numerical (smoothing band of the square-root orifice law)"}
  l_th:    {value: 0.1,    unit: m,     range: [1.0e-4, 100], source: "assumed (outlet pipe length, reed -> cylinder high side)"}
  D_th:    {value: 0.01,   unit: m,     range: [1.0e-4, 1], source: "assumed (outlet pipe bore)"}
  l_r:     {value: 0.1,    unit: m,     range: [1.0e-4, 100], source: "assumed (return pipe length, cylinder low side -> accumulator; l_tl of eq 32)"}
  D_r:     {value: 0.01,   unit: m,     range: [1.0e-4, 1], source: "assumed (return pipe bore)"}
  l_tl:    {value: 0.05,   unit: m,     range: [1.0e-4, 100], source: "assumed (inlet pipe length, accumulator -> inlet reed)"}
  D_tl:    {value: 0.01,   unit: m,     range: [1.0e-4, 1], source: "assumed (inlet pipe bore)"}
  xi_sum:  {value: 2,      unit: "1",   range: [0, 1000],   source: "assumed (sum of the three minor-loss coefficients xi_i, each pipe)"}
  V_th:    {value: 8.0e-5, unit: m^3,   range: [1.0e-9, 1], source: "calibrated: straightness of flow vs load, Figs 4-5 (outlet node: valve cavity + hose-equivalent volume)"}
  V_tl:    {value: 5.0e-6, unit: m^3,   range: [1.0e-9, 1], source: "assumed (inlet node: valve cavity + pipe share)"}
  V_g0:    {value: 1.0e-4, unit: m^3,   range: [1.0e-7, 1], source: "assumed (accumulator N2 volume at pre-charge)"}
  n_poly:  {value: 1,      unit: "1",   range: [1, 1.67],   source: "Boyle (isothermal accumulator gas, corrected eq 33)"}

mechanical:
  A_L:     {value: 1.9e-4, unit: m^2,   range: [1.0e-7, 1], source: "calibrated: blocked load 16-18 kg and straight flow-vs-load lines at 200/250 Hz, Figs 4-5 (effective piston area; STARTING_PARAMETERS had 1.75e-4 with other modelling choices)"}
  l_0:     {value: 0.05,   unit: m,     range: [1.0e-4, 10], source: "assumed (initial fluid length of the high side, eq 31)"}
  m_pist:  {value: 0.3,    unit: kg,    range: [0, 1000],   source: "assumed (cylinder piston + rod, added to the load mass)"}
  c_L:     {value: 150,    unit: N s/m, range: [0, 1.0e+6],  source: "assumed (seal viscous friction, eq 35)"}
  F_s:     {value: 10,     unit: N,     range: [0, 1.0e+5],  source: "assumed (static friction; F_d = F_s/3, eq 36)"}
  v_min:   {value: 1.0e-4, unit: m/s,   range: [1.0e-9, 1], source: "assumed (Karnopp stick band, eq 36)"}
  g:       {value: 9.80665, unit: m/s^2, range: [0, 100],   source: "standard gravity (eq 35)"}
