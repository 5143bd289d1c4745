"""
The package installs what it imports: setup.py, requirements.txt and package.xml agree.

Every third-party top-level import in periwave_ros/ and launch/ (an ast walk, lazy imports
inside functions included) is either a ROS package that package.xml depends on, or a Python
distribution that setup.py's ``install_requires`` declares; each of those is pinned in
requirements.txt and is in package.xml (a rosdep key, or named in its pip-only comment).
"""

import ast
import functools
import importlib.metadata
import os
import re
import sys

from catkin_pkg.package import parse_package
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# import name -> the distribution that provides it (PyPI name)
IMPORT_DISTRIBUTIONS = {
    'yaml': 'PyYAML',
    'serial': 'pyserial',
    'numpy': 'numpy',
    'dynamixel_sdk': 'dynamixel-sdk',
    'mcap': 'mcap',
    'mcap_ros2': 'mcap-ros2-support',
    'rosbags': 'rosbags',
    'matplotlib': 'matplotlib',
    'mujoco': 'mujoco',
    'dask': 'dask',
    'distributed': 'distributed',
    'scipy': 'scipy',
    'pandas': 'pandas',
    'optuna': 'optuna',
    'cma': 'cma',
    'foxglove': 'foxglove-sdk',
    'setuptools': 'setuptools',
}
# distribution -> its rosdep key, for those that have one (package.xml exec_depend)
ROSDEP_KEYS = {
    'numpy': 'python3-numpy',
    'PyYAML': 'python3-yaml',
    'pyserial': 'python3-serial',
    'matplotlib': 'python3-matplotlib',
    'scipy': 'python3-scipy',
    'pandas': 'python3-pandas',
    'dynamixel-sdk': 'dynamixel_sdk',
}
# the ROS packages whose Python modules the package may import (package.xml must depend on
# the one of each import's name): rclpy and the standard interfaces of STYLE.md
ROS_PACKAGES = {'rclpy', 'std_msgs', 'std_srvs', 'sensor_msgs', 'geometry_msgs',
                'visualization_msgs', 'lifecycle_msgs', 'diagnostic_msgs', 'rcl_interfaces',
                'rosgraph_msgs', 'builtin_interfaces', 'ament_index_python', 'launch',
                'launch_ros'}


def canonical(name: str) -> str:
    """Return a distribution name as PEP 503 normalizes it (extras dropped)."""
    return re.sub(r'[-_.]+', '-', name.split('[')[0]).lower()


def requirement_name(text: str) -> str:
    """Return the distribution name of a requirement line (``dask[distributed]==1`` -> dask)."""
    return canonical(re.split(r'[<>=!~;\s]', text.strip(), maxsplit=1)[0])


def third_party_imports(root: str):
    """Return {top-level import name: [files]} of the imports in ``root`` not stdlib or ours."""
    found = {}
    for folder, _, files in os.walk(root):
        for name in files:
            if not name.endswith('.py'):
                continue
            path = os.path.join(folder, name)
            with open(path, encoding='utf-8') as handle:
                tree = ast.parse(handle.read(), path)
            for node in ast.walk(tree):
                if isinstance(node, ast.Import):
                    modules = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    modules = [node.module]
                else:
                    continue
                for module in modules:
                    top = module.split('.')[0]
                    if top in sys.stdlib_module_names or top == 'periwave_ros':
                        continue
                    found.setdefault(top, []).append(os.path.relpath(path, ROOT))
    return found


def install_requires():
    """Return setup.py's install_requires, read with ast (setup.py is not run)."""
    with open(os.path.join(ROOT, 'setup.py'), encoding='utf-8') as handle:
        tree = ast.parse(handle.read())
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'install_requires':
            return [ast.literal_eval(item) for item in node.value.elts]
    raise AssertionError('setup.py has no install_requires')


def requirements():
    """Return {canonical name: line} of requirements.txt."""
    out = {}
    with open(os.path.join(ROOT, 'requirements.txt'), encoding='utf-8') as handle:
        for line in handle:
            line = line.split('#')[0].strip()
            if line:
                out[requirement_name(line)] = line
    return out


def package_xml():
    """Return (exec_depend names, the text of package.xml)."""
    path = os.path.join(ROOT, 'package.xml')
    with open(path, encoding='utf-8') as handle:
        text = handle.read()
    return {d.name for d in parse_package(path).exec_depends}, text


def declared():
    """Return the canonical names of install_requires (``dask[distributed]`` adds distributed)."""
    names = {requirement_name(r) for r in install_requires()}
    if 'dask' in names and any('dask[distributed]' in r for r in install_requires()):
        names.add('distributed')
    return names


def test_every_third_party_import_is_declared():
    depends, _ = package_xml()
    names = declared()
    problems = []
    found = third_party_imports(os.path.join(ROOT, 'periwave_ros'))
    for module, files in third_party_imports(os.path.join(ROOT, 'launch')).items():
        found.setdefault(module, []).extend(files)  # the launch files are installed too
    assert {'launch', 'launch_ros', 'rclpy'} <= set(found)  # the walk sees both trees
    for module, files in sorted(found.items()):
        where = ', '.join(sorted(set(files))[:3])
        if module in ROS_PACKAGES:
            if module not in depends:
                problems.append(f'{module} ({where}): a ROS package missing from package.xml')
        elif module not in IMPORT_DISTRIBUTIONS:
            problems.append(f'{module} ({where}): unknown import: add its distribution to '
                            'IMPORT_DISTRIBUTIONS here and declare it in setup.py')
        elif canonical(IMPORT_DISTRIBUTIONS[module]) not in names:
            problems.append(f'{module} ({where}): {IMPORT_DISTRIBUTIONS[module]} is not in '
                            'setup.py install_requires')
    assert not problems, '\n'.join(problems)


@functools.lru_cache(maxsize=1)
def _installed():
    return importlib.metadata.packages_distributions()  # reads every installed RECORD: once


@pytest.mark.parametrize('module', sorted(IMPORT_DISTRIBUTIONS))
def test_the_import_table_names_the_distribution_that_provides_it(module):
    # the table checked against the installed packages' own metadata (RECORD files)
    provided = _installed().get(module)
    if provided is None:
        pytest.skip(f'{module} is not installed here')
    assert canonical(IMPORT_DISTRIBUTIONS[module]) in {canonical(d) for d in provided}


def test_install_requires_are_pinned_in_requirements_txt():
    pinned = requirements()
    missing = [r for r in install_requires() if requirement_name(r) not in pinned]
    assert not missing, f'in setup.py install_requires but not in requirements.txt: {missing}'


def test_install_requires_are_in_package_xml():
    depends, text = package_xml()
    comment = re.search(r'<!-- pip-only:(.*?)-->', text, re.S)
    assert comment, 'package.xml lacks its pip-only comment'
    pip_only = {requirement_name(word) for word in comment.group(1).split()
                if re.fullmatch(r'[A-Za-z0-9_.\-]+(\[[a-z,]+\])?', word)}
    problems = []
    for requirement in install_requires():
        name = requirement_name(requirement)
        if name == 'setuptools':
            continue  # the build's own (ament_python)
        key = {canonical(d): k for d, k in ROSDEP_KEYS.items()}.get(name)
        if key is not None:
            if key not in depends:
                problems.append(f'{requirement}: package.xml lacks <exec_depend>{key}')
            if name in pip_only:
                problems.append(f'{requirement}: has a rosdep key, yet listed as pip-only')
        elif name not in pip_only:
            problems.append(f'{requirement}: neither a rosdep key nor in the pip-only comment')
    assert not problems, '\n'.join(problems)


def test_license_file_is_the_apache_license():
    _, text = package_xml()
    assert '<license>Apache-2.0</license>' in text
    with open(os.path.join(ROOT, 'LICENSE'), encoding='utf-8') as handle:
        license_text = handle.read()
    assert 'Apache License' in license_text and 'Version 2.0, January 2004' in license_text
    assert 'END OF TERMS AND CONDITIONS' in license_text
    # all nine sections of the terms
    for number, title in enumerate(('Definitions', 'Grant of Copyright License',
                                    'Grant of Patent License', 'Redistribution',
                                    'Submission of Contributions', 'Trademarks',
                                    'Disclaimer of Warranty', 'Limitation of Liability',
                                    'Accepting Warranty or Additional Liability'), start=1):
        assert f'{number}. {title}.' in license_text
