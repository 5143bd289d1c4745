# Traversal of rugose ground (Fig. 7A) on the twin: a 10 cm step whose top is a field of random
# blocks (mean neighbour height difference 0.6 x the robot height), ahead of the head (the
# direction of travel on the one-way legs; --set terrain_side=tail for the rigid legs of
# before), 3 seeds, 5 cycles (the paper ran 10).
name: twin_rugose
world: rugose
fixed: {phi: 4.71238898038469, terrain_side: head, terrain_step_distance: 0.05,
        terrain_step_height: 0.10}
grid:
  a_vert_deg: [35.0, 50.0, 65.0, 80.0]
  delta_l: [0.0, 0.01]
repeats: 3
cycles: 5
