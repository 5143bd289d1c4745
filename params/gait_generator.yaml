# Generated from the parameter specs by scripts/regenerate_docs.py; do not edit.
# Units in [brackets]; ranges inclusive. Load with
#   ros2 run periwave_ros gait_generator --ros-args --params-file THIS_FILE
gait_generator:
  ros__parameters:
    phi: 4.71238898038469  # [rad] [0, 6.28319]
    a_vert_deg: 35.0  # [deg] [0, 90]
    delta_l: 0.01  # [m] [0, 0.05]
    l_ext: 0.015  # [m] [0, 0.1]
    k: 1.0  # [-4, 4]
    frequency: 0.025330295910584444  # [Hz] [0, 2]
    cycles: 0  # [0, 1e+06]
    autostart: false  # read-only
    pause_on_bridge_fault: true
    bridge_timeout: 0.5  # [s] [0, 60]
    apply_at_cycle_boundary: false
    ramp_time: 2.0  # [s] [0.1, 60]
    phi_rate_max: 0.5  # [rad/s] [0.001, 10]
    a_vert_rate_max_deg: 10.0  # [deg/s] [0.001, 180]
    delta_l_rate_max: 0.005  # [m/s] [1e-05, 0.1]
    l_ext_rate_max: 0.005  # [m/s] [1e-05, 0.1]
    k_rate_max: 0.1  # [1/s] [0.0001, 10]
    frequency_rate_max: 0.05  # [Hz/s] [0.0001, 10]
    duplicate_check_time: 1.0  # [s] [0, 10] read-only
    num_joints: 4  # [1, 16] read-only
    publish_rate: 100.0  # [Hz] [1, 1000] read-only
    pitch_limit_deg: 90.0  # [deg] [0, 90] read-only
    joint_length_min: 0.005  # [m] [0, 0.1] read-only
    joint_length_max: 0.035  # [m] [0, 0.1] read-only
    cord_length_min: 0.03  # [m] [0, 1] read-only
    max_pulley_speed: 4.7752  # [rad/s] [0.01, 50] read-only
    geometry_d: 0.0475  # [m] [0.001, 1] read-only
    geometry_l_c: 0.0285  # [m] [0.001, 1] read-only
    pulley_radius: 0.005  # [m] [0.0005, 0.1] read-only
    cord_model: 'paper'  # one of 'paper', 'geometric' read-only
