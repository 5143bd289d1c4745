"""
The twin publishes how well its physics keeps up with the wall clock (twin/real_time_factor).

``analyze`` excludes twin trials that fell behind real time (test_analysis.py); this checks
that the real ``twin`` executable publishes the factor, and the recorder's default selection
records it (a topic of the ``twin`` node).
"""

import os
import select
import signal
import subprocess
import sys

from harness import Harness
from periwave_ros.core.topic_selection import is_default_topic
from periwave_ros.twin import window_factor
import pytest
from std_msgs.msg import Float64

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class Snap:
    """The two clocks of a PlantSnapshot."""

    def __init__(self, sim_time, wall_time):
        self.sim_time, self.wall_time = sim_time, wall_time

    @property
    def real_time_factor(self):
        return self.sim_time / self.wall_time if self.wall_time > 0 else 1.0


@pytest.mark.parametrize('before, after, factor', [
    (Snap(10.0, 10.0), Snap(11.0, 11.0), 1.0),   # kept up
    (Snap(10.0, 10.0), Snap(10.6, 11.0), 0.6),   # 0.6 s simulated in a second of wall time
    (Snap(50.0, 60.0), Snap(0.4, 0.5), 0.8),     # a ~/reset in between: since the reset
])
def test_window_factor(before, after, factor):
    assert window_factor(before, after) == pytest.approx(factor)


def test_the_twin_publishes_its_real_time_factor_and_the_recorder_records_it(rclpy_context):
    assert is_default_topic('/twin/real_time_factor', ['twin'])
    process = subprocess.Popen([sys.executable, '-m', 'periwave_ros.twin'], cwd=ROOT,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    harness = Harness(rclpy_context)
    try:
        ready, _, _ = select.select([process.stdout], [], [], 30.0)
        line = process.stdout.readline().strip() if ready else ''
        assert line.startswith('/dev/'), line
        factors = harness.collect(Float64, '/twin/real_time_factor')
        harness.spin_until(lambda: len(factors) >= 2, 20.0, 'twin/real_time_factor')
        # idle physics on this machine: near real time (a bound, not a timing measurement)
        assert all(0.2 < f.data < 1.5 for f in factors), [f.data for f in factors]
    finally:
        harness.close()
        process.send_signal(signal.SIGINT)
        assert process.wait(timeout=15) == 0
