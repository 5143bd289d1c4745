"""
launch_plan: what ``launch/periwave.launch.py`` starts, decided without launch or rclpy.

``ros2 launch periwave_ros periwave.launch.py`` resolves its arguments and asks :func:`plan`
what to start: the parameter files of each node (the shipped ``params/*.yaml`` that bringup's
nodes start with as their defaults, ``robot_geometry.yaml`` for both gait and kinematics, then
the lab's ``params_file``), the virtual bus or the twin when ``port`` is empty, and whether the
bridge is taken on from ``inactive`` to ``active``. Every argument is checked here first:
a bad one is one line naming it, its value and what it may be (:class:`LaunchArgError`).
Pure Python, so the test suite checks the decisions where launch_ros is not installed.
"""

import os
from typing import Dict, List, NamedTuple, Optional, Sequence

import yaml

WORLDS = ('none', 'flat', 'step', 'rugose')  # none: the bare virtual bus; else the twin's terrain
TORQUE_POLICIES = ('', 'manual', 'on_start')  # '': see :func:`torque_policy`
BAUD_RATES = (9600, 57600, 115200, 1000000, 2000000, 3000000, 4000000)  # the 2XL430's
BRIDGE = 'dynamixel_bridge'
# the nodes that take the shared geometry (gait_generator checks feasibility with it,
# cable_kinematics computes the cords with it: they must agree)
GEOMETRY_NODES = ('gait_generator', 'cable_kinematics')
# launch argument -> (default, description); the README's table is checked against these
ARGUMENTS = {
    'port': ('', "the U2D2's serial port; empty: start the virtual bus (or the twin) and "
             'use it'),
    'baud_rate': ('1000000', 'bit/s of the bus (the bridge and the virtual bus)'),
    'world': ('none', "with an empty port: 'none' (the bare virtual bus) or the twin's "
              "terrain: 'flat', 'step', 'rugose'"),
    'record': ('true', 'run bag_recorder, which records from its start (true/false)'),
    'output_dir': ('bags', "bag_recorder's output_dir"),
    'params_file': ('', 'a lab parameter file loaded into every node after the shipped ones'),
    'namespace': ('', 'namespace of every node and topic (/diagnostics stays global)'),
    'torque_policy': ('', "'manual' (stay inactive, torque off), 'on_start' (activate: "
                      "torque on); empty: the parameter files' dynamixel_bridge "
                      "torque_policy with a port, 'on_start' on the virtual bus"),
}


class LaunchArgError(ValueError):
    """A launch argument that is refused; the message names it, its value and the bound."""


class Plan(NamedTuple):
    """What the launch file starts, with which parameter files."""

    namespace: str  # '' or '/name'
    port: Optional[str]  # None: the virtual bus (or the twin) on the launch's link path
    baud_rate: int
    world: str  # 'none' or a twin terrain
    record: bool
    output_dir: str
    params_files: Dict[str, List[str]]  # node -> its files, in load order
    params_file: str  # the lab's file ('' if none), also given to the twin
    activate: bool  # take the bridge on to active (torque on) once inactive

    @property
    def virtual(self) -> bool:
        """Tell whether the launch starts the servos too (the virtual bus or the twin)."""
        return self.port is None

    def node_name(self, node: str) -> str:
        """Return the fully qualified name of ``node`` ('/ns/node')."""
        return f'{self.namespace}/{node}'

    def service(self, node: str, name: str) -> str:
        """Return the fully qualified name of ``node``'s service ``name``."""
        return f'{self.node_name(node)}/{name}'


def _truth(name: str, text: str) -> bool:
    value = text.strip().lower()
    if value in ('true', '1', 'yes'):
        return True
    if value in ('false', '0', 'no'):
        return False
    raise LaunchArgError(f'{name}:={text!r}: must be true or false')


def namespace_of(text: str) -> str:
    """Return ``text`` as a namespace ('' or '/a/b'); refuse what ROS would refuse."""
    parts = [p for p in text.strip().split('/') if p]
    for part in parts:
        if not (part[0].isalpha() or part[0] == '_') or not all(
                c.isalnum() or c == '_' for c in part):
            raise LaunchArgError(f'namespace:={text!r}: each part must be letters, digits and '
                                 'underscores, not starting with a digit')
    return ''.join('/' + p for p in parts)


def shipped_files(share_dir: str, node: str) -> List[str]:
    """Return the shipped parameter files of ``node`` under ``share_dir``, in load order."""
    params = os.path.join(share_dir, 'params')
    files = []
    own = os.path.join(params, f'{node}.yaml')
    if os.path.exists(own):
        files.append(own)
    if node in GEOMETRY_NODES:
        files.append(os.path.join(params, 'robot_geometry.yaml'))
    return files


def torque_policy(files: Sequence[str], namespace: str = '') -> Optional[str]:
    """
    Return the ``torque_policy`` the bridge gets from ``files`` (the last file that sets it).

    A file sets it under the node's fully qualified name (``/dynamixel_bridge``, or
    ``/ns/dynamixel_bridge`` in a namespace; the leading slash may be left out) or under the
    wildcards ``/**`` and ``/ns/**``, as rcl matches them; a node-name entry wins over a
    wildcard in the same file. None if no file sets it.
    """
    node = f'{namespace}/{BRIDGE}'
    names = {node, node.lstrip('/'), '/**', f'{namespace}/**'}
    found = None
    for path in files:
        with open(path, encoding='utf-8') as handle:
            content = yaml.safe_load(handle) or {}
        if not isinstance(content, dict):
            raise LaunchArgError(f'{path}: not a ROS parameter file (a mapping of node names)')
        in_file = {}
        for key, entry in content.items():
            params = (entry or {}).get('ros__parameters', {}) if isinstance(entry, dict) else {}
            if str(key) in names and 'torque_policy' in params:
                in_file['wild' if str(key).endswith('**') else 'node'] = params['torque_policy']
        found = in_file.get('node', in_file.get('wild', found))
    return found


def plan(values: Dict[str, str], share_dir: str) -> Plan:
    """Return what to start for the resolved launch arguments ``values``; raise LaunchArgError."""
    values = {name: str(values.get(name, default)) for name, (default, _) in ARGUMENTS.items()}
    namespace = namespace_of(values['namespace'])
    try:
        baud = int(values['baud_rate'])
    except ValueError:
        baud = -1
    if baud not in BAUD_RATES:
        raise LaunchArgError(f"baud_rate:={values['baud_rate']!r}: one of "
                             + ', '.join(str(b) for b in BAUD_RATES) + ' bit/s')
    world = values['world'].strip()
    if world not in WORLDS:
        raise LaunchArgError(f'world:={world!r}: one of ' + ', '.join(WORLDS))
    port = values['port'].strip() or None
    if port is not None and world != 'none':
        raise LaunchArgError(f'world:={world!r}: the twin stands in for the servos: only with '
                             f'an empty port (port:={port!r} given)')
    params_file = values['params_file'].strip()
    if params_file:
        params_file = os.path.abspath(os.path.expanduser(params_file))
        if not os.path.isfile(params_file):
            raise LaunchArgError(f'params_file:={values["params_file"]!r}: no such file')
    policy = values['torque_policy'].strip()
    if policy not in TORQUE_POLICIES:
        raise LaunchArgError(f'torque_policy:={policy!r}: one of manual, on_start (or empty)')
    nodes = ('gait_generator', 'cable_kinematics', BRIDGE, 'bag_recorder', 'robot_markers')
    files = {node: shipped_files(share_dir, node) + ([params_file] if params_file else [])
             for node in nodes}
    if not policy:
        policy = 'on_start' if port is None else (
            torque_policy(files[BRIDGE], namespace) or 'manual')
    return Plan(namespace=namespace, port=port, baud_rate=baud, world=world,
                record=_truth('record', values['record']),
                output_dir=os.path.expanduser(values['output_dir']), params_files=files,
                params_file=params_file, activate=policy == 'on_start')


def virtual_bus_command(plan_: Plan, executable_dir: str, link_path: str,
                        parent_pid: Optional[int] = None) -> List[str]:
    """
    Return the command of the virtual bus (``world`` none) or of the twin.

    Both print the pseudo terminal's path on stdout once they serve it, and make
    ``link_path`` a symlink to it first: the bridge's ``port`` is that fixed path, so the
    launch file knows it before the bus runs. They pace the bytes at the baud rate (as
    bringup's bus does) and end with ``parent_pid`` (``--parent-pid``; None: left out, for
    :mod:`periwave_ros.launch_shield` to add its own).
    """
    name = 'virtual_servos' if plan_.world == 'none' else 'twin'
    command = [os.path.join(executable_dir, name), '--ids', '1-8', '--baud',
               str(plan_.baud_rate), '--pace', '--link', link_path]
    if parent_pid is not None:
        command += ['--parent-pid', str(parent_pid)]
    if name == 'twin':
        command += ['--ros-args']
        if plan_.params_file:  # first: the world argument below wins over the lab's file
            command += ['--params-file', plan_.params_file]
        command += ['-p', f'world:={plan_.world}']
        if plan_.namespace:
            command += ['-r', f'__ns:={plan_.namespace}']
    return command


def calibration_answer(text: str) -> Optional[bool]:
    """
    Read the answer of ``ros2 service call .../capture_calibration`` from its stdout ``text``.

    It prints the response as rclpy's repr, ``std_srvs.srv.Trigger_Response(success=True,
    message='...')``; None until that line is complete, then whether it succeeded.
    """
    start = text.find('Trigger_Response(')
    if start < 0 or not text[start:].rstrip().endswith(')'):
        return None
    return text[start:].startswith('Trigger_Response(success=True')


def device_path_printed(text: str, link_path: str) -> bool:
    """
    Tell whether the bus's stdout ``text`` holds the line with its device path.

    With ``--link`` both buses print the link's path (their ``device_path``), once they serve;
    a /dev/pts path is taken too (a bus started without the link).
    """
    return any(line.strip() == link_path or line.strip().startswith('/dev/')
               for line in text.splitlines())
