"""Build script for the periwave_ros ament_python package."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'periwave_ros'

EXECUTABLES = {
    'gait_generator': 'periwave_ros.gait_generator:main',
    'cable_kinematics': 'periwave_ros.cable_kinematics:main',
    'dynamixel_bridge': 'periwave_ros.dynamixel_bridge:main',
    'virtual_servos': 'periwave_ros.virtual_servos:main',
    'servo_setup': 'periwave_ros.servo_setup:main',
    'bringup': 'periwave_ros.bringup:main',
    'bag_recorder': 'periwave_ros.bag_recorder:main',
    'bag_player': 'periwave_ros.bag_player:main',
    'bag_tool': 'periwave_ros.bag_tool:main',
    'trial_runner': 'periwave_ros.trial_runner:main',
    'analyze': 'periwave_ros.analyze:main',
    'twin': 'periwave_ros.twin:main',
    'twin_sweep': 'periwave_ros.twin_sweep:main',
    'twin_fit': 'periwave_ros.twin_fit:main',
    'gait_search': 'periwave_ros.gait_search:main',
    'robot_markers': 'periwave_ros.robot_markers:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/params', glob('params/*.yaml')),
        # glob('params/*.yaml') does not descend: the protocols need their own entry
        ('share/' + PACKAGE + '/params/protocols', glob('params/protocols/*.yaml')),
        ('share/' + PACKAGE + '/params/twin',
         glob('params/twin/*.yaml') + glob('params/twin/*.csv')),
        ('share/' + PACKAGE + '/msg_docs', glob('msg_docs/*.md')),
        ('share/' + PACKAGE + '/foxglove', glob('share/foxglove/*.json')),
        ('share/' + PACKAGE + '/launch', glob('launch/*.launch.py')),
    ],
    # every third-party distribution the package imports, one a line so that additions merge
    # (test/test_packaging.py checks them against an ast walk of periwave_ros/, requirements.txt,
    # which pins the versions the tests ran with, and package.xml)
    install_requires=[
        'setuptools',
        'numpy>=1.26',
        'PyYAML>=6.0',
        'pyserial>=3.5',
        'dynamixel-sdk',
        'mcap',
        'mcap-ros2-support',
        'rosbags',  # metadata.yaml and the QoS YAML of bags
        'matplotlib',  # analyze's figures, the twin's renders
        'scipy',  # the analysis
        'pandas',  # the analysis
        'mujoco',  # the digital twin
        'dask[distributed]',  # twin sweeps on a cluster
        'optuna',  # fitting the twin's model
        'cma',  # fitting the twin's model
        'foxglove-sdk',  # bringup --foxglove
    ],
    zip_safe=True,
    maintainer='periwave_ros maintainers',
    maintainer_email='maintainers@periwave-ros.org',
    description='ROS 2 control for the cable-driven peristaltic-wave robot.',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={
        'console_scripts': [f'{name} = {target}' for name, target in EXECUTABLES.items()],
    },
)
