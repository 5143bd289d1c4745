"""
The documentation registry: every node's parameter table, for docs/parameters.md and params/.

It sits above every table (gait and kinematics in :mod:`periwave_ros.core.config`, the
bridge's, the recorder's and the player's) and no node imports it: only the one generator,
``scripts/regenerate_docs.py``, and ``test/test_docs.py``, which keeps the committed files
in step with the specs.
"""

from typing import Any, Dict

from periwave_ros.core import config
from periwave_ros.core import params as P
from periwave_ros.core.bridge_logic import BRIDGE_TABLE
from periwave_ros.core.recording import PLAYER_TABLE, RECORDER_TABLE

# every node whose parameters are described by a ParamTable: README rows and params/*.yaml
TABLES: Dict[str, P.ParamTable] = {
    'gait_generator': config.GAIT_TABLE, 'cable_kinematics': config.KINEMATICS_TABLE,
    'dynamixel_bridge': BRIDGE_TABLE, 'bag_recorder': RECORDER_TABLE,
    'bag_player': PLAYER_TABLE}
PARAMS_HEADER = ('# Generated from the parameter specs by scripts/regenerate_docs.py; do not '
                 'edit.\n'
                 '# Units in [brackets]; ranges inclusive. Load with\n'
                 '#   ros2 run periwave_ros NODE --ros-args --params-file THIS_FILE\n')
GEOMETRY_HEADER = (
    '# Generated from GEOMETRY_SPECS (periwave_ros/core/config.py) by '
    "scripts/regenerate_docs.py. The robot's\n# geometry, for every node at once: "
    'gait_generator checks feasibility with it, cable_kinematics computes the cords\n# with '
    'it, so both must get the same values. Load it into both (after their own files):\n'
    '#   ros2 run periwave_ros gait_generator --ros-args --params-file robot_geometry.yaml\n'
    '#   ros2 run periwave_ros cable_kinematics --ros-args --params-file '
    'robot_geometry.yaml\n')


def readme_tables() -> str:
    """Return docs/parameters.md's parameter tables, generated from the specs."""
    return '\n'.join(f'## {name}\n\n{table.markdown_rows()}\n'
                     for name, table in TABLES.items())


def geometry_yaml() -> str:
    """Return params/robot_geometry.yaml: the shared geometry for every node ('/**')."""
    return GEOMETRY_HEADER + yaml_block("'/**'", config.GEOMETRY_TABLE)


def params_yaml(node_name: str) -> str:
    """Return the params/<node>.yaml text of a node: every parameter at its default."""
    header = PARAMS_HEADER.replace('NODE', node_name)
    return header + yaml_block(node_name, TABLES[node_name])


def yaml_block(node_name: str, table: P.ParamTable) -> str:
    """Return a ``node: ros__parameters:`` YAML block of a table's defaults, units in comments."""
    lines = [f'{node_name}:', '  ros__parameters:']
    for spec in table.specs.values():
        value = spec.default
        if isinstance(value, tuple):
            text = '[' + ', '.join(_yaml_scalar(v) for v in value) + ']'
        else:
            text = _yaml_scalar(value)
        note = f'[{spec.unit}] ' if spec.unit else ''
        note += spec.bounds_text + (' read-only' if spec.read_only else '')
        line = f'    {spec.name}: {text}' + (f'  # {note.strip()}' if note.strip() else '')
        if isinstance(value, tuple) and not value:
            # rcl's params-file parser refuses empty sequences: leave the default unset
            line = f'    # {spec.name}: {text}  (empty by default; rcl refuses empty lists here)'
        lines.append(line)
    return '\n'.join(lines) + '\n'


def _yaml_scalar(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return "'" + value.replace("'", "''") + "'"
    return str(value)
