"""
The dynamixel_bridge as a hardware component, ROS-free, split as ros2_control splits one.

* :mod:`.system`: :class:`~.system.DynamixelSystem`, the bus and the servos' state machine
  (configure, activate, deactivate, cleanup and error; the cycle's write of the goals and read
  of the states), after ``hardware_interface::SystemInterface``;
* :mod:`.bring_up`: configure and reconnect: identify, check and set up the servos;
* :mod:`.services`: the node's services on the system (reboot, calibration, torque-off reports);
* :mod:`.loop`: :class:`~.loop.ControlLoop`, the control thread: the deadline schedule, goals
  written on arrival and the slow poll between cycles, as a controller manager's update loop.

The node (:mod:`periwave_ros.dynamixel_bridge`) only maps ROS (parameters, topics, services,
lifecycle) onto them; the decisions stay in :class:`periwave_ros.core.bridge_core.BridgeCore`.
"""
