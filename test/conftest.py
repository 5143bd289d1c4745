"""
Test-session isolation: every run gets a DDS domain of its own, on localhost only.

Two test runs on one machine must never hear each other, so the domain id is not random: the
session takes an exclusive lock on a per-id lock file and keeps it until the run ends.
Subprocesses started by tests inherit the environment set here.
"""

import fcntl
import gc
import os
import random
import sys
import tempfile

import pytest

_LOCK_HANDLE = None


def _claim_domain_id():
    ids = list(range(10, 100))
    random.shuffle(ids)
    lock_dir = os.path.join(tempfile.gettempdir(), 'periwave_ros_test_domains')
    os.makedirs(lock_dir, exist_ok=True)
    for domain_id in ids:
        handle = open(os.path.join(lock_dir, f'{domain_id}.lock'), 'w')
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.close()
            continue
        return domain_id, handle
    raise RuntimeError(f'no free ROS domain id in 10..99 (lock files in {lock_dir})')


def pytest_configure(config):
    global _LOCK_HANDLE
    if 'PERIWAVE_TEST_DOMAIN_ID' in os.environ:  # set by a parent run: reuse its claim
        os.environ['ROS_DOMAIN_ID'] = os.environ['PERIWAVE_TEST_DOMAIN_ID']
    else:
        domain_id, _LOCK_HANDLE = _claim_domain_id()
        os.environ['ROS_DOMAIN_ID'] = str(domain_id)
        os.environ['PERIWAVE_TEST_DOMAIN_ID'] = str(domain_id)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.pop('ROS_STATIC_PEERS', None)
    try:
        _timeout_scale()  # PERIWAVE_TEST_TIMEOUT_SCALE: a bad value stops the run at once
    except ValueError as error:
        raise pytest.UsageError(str(error)) from None


def _timeout_scale():
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from harness import timeout_scale
    return timeout_scale()


def pytest_report_header(config):
    return (f"ROS_DOMAIN_ID={os.environ.get('ROS_DOMAIN_ID')} "
            f"ROS_AUTOMATIC_DISCOVERY_RANGE={os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE')} "
            f'PERIWAVE_TEST_TIMEOUT_SCALE={_timeout_scale():g}')


_PRIVATE_DOMAIN = []  # (domain id, lock handle) of private_rclpy_context, claimed once


def _private_domain_id() -> int:
    if not _PRIVATE_DOMAIN:
        _PRIVATE_DOMAIN.append(_claim_domain_id())
    return _PRIVATE_DOMAIN[0][0]


@pytest.fixture
def rclpy_context():
    """Yield an initialised rclpy Context of the test's own, shut down afterwards."""
    yield from _context(None)


@pytest.fixture
def private_rclpy_context():
    """
    Yield the same, in a ROS domain of the session's own that no subprocess joins.

    For in-process nodes that a later test's stack must never see: the in-process bridges of
    test_dynamixel_bridge stayed in the graph after their context was destroyed (a handle
    still held somewhere keeps rcl from finishing it), and every later ``bringup`` refused
    the domain for "another periwave stack: node /dynamixel_bridge".
    """
    yield from _context(_private_domain_id())


def _context(domain_id):
    import rclpy
    from rclpy.context import Context
    context = Context()
    rclpy.init(context=context, domain_id=domain_id)
    try:
        yield context
    finally:
        rclpy.try_shutdown(context=context)
        # a shut-down context keeps its DDS participant, and the participant still lists
        # the nodes of the test, until the context is destroyed: the next test's bringup
        # then saw "another periwave stack" (a bridge of this one). Destroy it now.
        gc.collect()
        context.destroy()
