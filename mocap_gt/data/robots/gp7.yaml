# A GP7-like 6-axis arm (nominal). Used by the simulator and as the default robot of `mocap-gt arm`.
# The link lengths are the public GP7 dimensions (reach 927 mm); the pulse-per-degree factors are
# NOMINAL placeholders, not Yaskawa's values: copy your controller's encoder resolution and gear
# ratios per axis before converting real pulse logs.
name: GP7 (nominal)
axes: [S, L, U, R, B, T]
pulses_per_degree: [1300.0, 1300.0, 1300.0, 700.0, 700.0, 400.0]
# axes 1-3 are held here by `mocap-gt arm plan`; axes 4-6 are swept by the plan
home_pulses: [0, 0, 0, 0, 0, 0]
# standard DH: a, d [m]; alpha, theta_offset [deg]
dh:
  - {a: 0.040, alpha_deg: -90, d: 0.330, theta_offset_deg: 0}
  - {a: 0.445, alpha_deg: 0,   d: 0.000, theta_offset_deg: -90}
  - {a: 0.040, alpha_deg: -90, d: 0.000, theta_offset_deg: 0}
  - {a: 0.000, alpha_deg: 90,  d: 0.440, theta_offset_deg: 0}
  - {a: 0.000, alpha_deg: -90, d: 0.000, theta_offset_deg: 0}
  - {a: 0.000, alpha_deg: 0,   d: 0.080, theta_offset_deg: 0}
# tool flange -> end-effector (row-major, m); identity = the controller reports the flange pose
T_flange_ee: [1, 0, 0, 0,  0, 1, 0, 0,  0, 0, 1, 0,  0, 0, 0, 1]
