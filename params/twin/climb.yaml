# Climbing (Fig. 6C) on the twin: a 10 cm step where the robot travels (ahead of its head: on
# the one-way legs the default wave carries the body head-first), success = one pair of legs
# on top within 5 cycles. The rigid legs of before walk tailward: add
# --set terrain_side=tail with them.
name: twin_climb
world: step
fixed: {phi: 4.71238898038469, terrain_side: head, terrain_step_height: 0.10,
        terrain_step_distance: 0.05}
grid:
  a_vert_deg: [35.0, 50.0, 65.0, 80.0]
  delta_l: [0.0, 0.01]
repeats: 1
cycles: 5
