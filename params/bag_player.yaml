# Generated from the parameter specs by scripts/regenerate_docs.py; do not edit.
# Units in [brackets]; ranges inclusive. Load with
#   ros2 run periwave_ros bag_player --ros-args --params-file THIS_FILE
bag_player:
  ros__parameters:
    bag: ''  # read-only
    # topics: []  (empty by default; rcl refuses empty lists here)
    rate: 1.0  # [factor] [0.01, 100] read-only
    loop: false  # read-only
    start_offset: 0.0  # [s] [0, 1e+09] read-only
    publish_clock: false  # read-only
    topic_prefix: '/replay'  # read-only
    prefix_topics: 'acted_on'  # one of 'acted_on', 'all' read-only
    discovery_time: 1.0  # [s] [0, 10] read-only
    allow_motor_topics: false  # read-only
    wait_for_subscribers_timeout: 5.0  # [s] [0, 60] read-only
