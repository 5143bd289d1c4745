"""The README, msg_docs/ and params/ say what the code does: checked, not hoped."""

import os
import re

from periwave_ros.core import param_docs
from periwave_ros.core import params as P
import pytest
import yaml

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def read(*parts):
    with open(os.path.join(ROOT, *parts), encoding='utf-8') as handle:
        return handle.read()


def test_parameter_tables_match_the_specs():
    readme = read('docs', 'parameters.md')
    begin, end = '<!-- params:begin -->\n', '<!-- params:end -->'
    assert begin in readme and end in readme
    block = readme[readme.index(begin) + len(begin):readme.index(end)]
    assert block == param_docs.readme_tables(), (
        'docs/parameters.md tables are out of date: regenerate with '
        '`python scripts/regenerate_docs.py`')


@pytest.mark.parametrize('node', sorted(param_docs.TABLES))
def test_params_yaml_is_the_generated_one_and_valid(node):
    text = read('params', f'{node}.yaml')
    assert text == param_docs.params_yaml(node), f'regenerate params/{node}.yaml'
    values = yaml.safe_load(text)[node]['ros__parameters']
    table = param_docs.TABLES[node]
    empty_lists = {n for n, s in table.specs.items() if s.default == ()}
    assert set(values) == set(table.specs) - empty_lists
    assert all(f'# {name}: []' in text for name in empty_lists)
    table.candidate(table.defaults(), values)  # every value passes its own checks


@pytest.mark.parametrize('node', sorted(param_docs.TABLES))
def test_descriptor_text_is_the_documented_text(node):
    readme = read('docs', 'parameters.md')
    for spec in param_docs.TABLES[node].specs.values():
        assert spec.full_description.replace('|', '\\|') in readme, spec.name


README_TOPICS = re.compile(r'^\| `(/?[a-z_]+)` \| ([a-z_]+/[A-Za-z]+)', re.MULTILINE)


def test_every_readme_topic_has_a_msg_docs_page_with_its_type():
    readme = read('README.md')
    section = readme[readme.index('## Topics'):readme.index('## Parameters')]
    topics = README_TOPICS.findall(section)
    assert len(topics) >= 8
    for topic, msg_type in topics:
        page = os.path.join(ROOT, 'msg_docs', topic.strip('/') + '.md')
        assert os.path.exists(page), f'no msg_docs page for {topic}'
        pkg, name = msg_type.split('/')
        assert f'{pkg}/msg/{name}' in read(page), f'{page} does not give the type {msg_type}'


def test_spec_descriptions_name_units():
    for table in param_docs.TABLES.values():
        for spec in table.specs.values():
            if spec.kind == P.FLOAT:
                assert spec.unit or spec.name == 'k', f'{spec.name} has no unit'


@pytest.mark.parametrize('node', sorted(param_docs.TABLES))
def test_params_yaml_loads_through_rcl(node, rclpy_context):
    """The file parses with rcl's own params-file parser and gives the spec defaults."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    context = Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file',
                                      os.path.join(ROOT, 'params', f'{node}.yaml')])
    try:
        probe = Node(node, context=context, allow_undeclared_parameters=True,
                     automatically_declare_parameters_from_overrides=True)
        values = {name: param.value for name, param in probe.get_parameters_by_prefix('').items()
                  if name not in ('use_sim_time', 'start_type_description_service')}
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
    table = param_docs.TABLES[node]
    assert values, 'no parameter came through'
    snapshot = table.candidate(table.defaults(), values)
    assert snapshot == table.defaults()


@pytest.mark.parametrize('node', ['gait_generator', 'cable_kinematics'])
def test_shared_geometry_file_reaches_both_nodes(node, rclpy_context, tmp_path):
    """params/robot_geometry.yaml is generated, and rcl applies it to both nodes."""
    import rclpy
    from rclpy.context import Context
    from rclpy.node import Node
    assert read('params', 'robot_geometry.yaml') == param_docs.geometry_yaml()
    changed = read('params', 'robot_geometry.yaml').replace('pulley_radius: 0.005',
                                                            'pulley_radius: 0.006')
    path = tmp_path / 'geometry.yaml'
    path.write_text(changed)
    context = Context()
    rclpy.init(context=context, args=['--ros-args', '--params-file', str(path)])
    try:
        probe = Node(node, context=context, allow_undeclared_parameters=True,
                     automatically_declare_parameters_from_overrides=True)
        assert probe.get_parameter('pulley_radius').value == 0.006
        probe.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
