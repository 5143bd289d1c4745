# Generated from the parameter specs by scripts/regenerate_docs.py; do not edit.
# Units in [brackets]; ranges inclusive. Load with
#   ros2 run periwave_ros dynamixel_bridge --ros-args --params-file THIS_FILE
dynamixel_bridge:
  ros__parameters:
    port: '/dev/ttyUSB0'  # read-only
    baud_rate: 1000000  # [bit/s] [9600, 4e+06] read-only
    motor_ids: [1, 2, 3, 4, 5, 6, 7, 8]  # [0, 252] read-only
    motor_names: ['motor1', 'motor2', 'motor3', 'motor4', 'motor5', 'motor6', 'motor7', 'motor8']  # read-only
    control_rate: 100.0  # [Hz] [1, 500]
    autostart: true  # read-only
    torque_policy: 'manual'  # one of 'manual', 'on_start'
    command_timeout: 0.25  # [s] [0.01, 10]
    position_min: [-12.5664, -12.5664, -12.5664, -12.5664, -12.5664, -12.5664, -12.5664, -12.5664]  # [rad] [-1600, 1600]
    position_max: [12.5664, 12.5664, 12.5664, 12.5664, 12.5664, 12.5664, 12.5664, 12.5664]  # [rad] [-1600, 1600]
    profile_velocity: 5.0  # [rad/s] [0, 6.3]
    profile_acceleration: 50.0  # [rad/s^2] [0, 5000]
    goal_catch_up_speed: 0.5  # [rad/s] [0.01, 6.3]
    goal_jump_threshold: 0.1  # [rad] [0, 10]
    bus_watchdog: 0.24  # [s] [0, 2.54]
    calibration_file: '~/.ros/periwave_ros/motor_calibration.yaml'  # read-only
    packet_timeout_margin: 0.004  # [s] [0.0005, 0.5] read-only
    servo_lost_timeout: 0.3  # [s] [0.01, 10]
    diagnostics_period: 1.0  # [s] [0.1, 60] read-only
    control_thread_priority: 0  # [0, 99]
