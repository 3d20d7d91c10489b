"""ament_python build of the dual_space_controller package (colcon build, or pip install)."""

from glob import glob

from setuptools import setup

PACKAGE = 'dual_space_controller'

# Executables: `ros2 run dual_space_controller <name>` after colcon build; console scripts after pip install.
ENTRY_POINTS = {
    'simulate': 'dual_space_controller.tools.simulate:main',
    'controller': 'dual_space_controller.ros.controller_node:main',
    'scara_plant': 'sim_plant.plant_node:main',
    'psd_camera': 'sim_plant.camera_node:main',
    'sim_hardware': 'sim_plant.sim_hardware:main',
    'controller_recorder': 'dual_space_controller.ros.controller_recorder:main',
    'experiment': 'dual_space_controller.tools.experiment:main',
    'recorder': 'dual_space_controller.bag.recorder_node:main',
    'replay': 'dual_space_controller.bag.replay_node:main',
    'recover_bag': 'dual_space_controller.bag.recover:main',
    'report': 'dual_space_controller.tools.report:main',
    'rerun': 'dual_space_controller.tools.rerun:main',
    'compare': 'dual_space_controller.tools.study.compare:compare_main',
    'sweep': 'dual_space_controller.tools.study.sweep:sweep_main',
    'faults': 'dual_space_controller.tools.faults:main',
}

setup(
    name=PACKAGE,
    version='0.1.0',
    packages=[PACKAGE, f'{PACKAGE}.core', f'{PACKAGE}.ros', f'{PACKAGE}.bag', f'{PACKAGE}.tools',
              f'{PACKAGE}.tools.study', f'{PACKAGE}.tools.faults', 'sim_plant'],
    data_files=[
        ('share/ament_index/resource_index/packages', [f'resource/{PACKAGE}']),
        (f'share/{PACKAGE}', ['package.xml']),
        (f'share/{PACKAGE}/config', glob('config/*.yaml') + glob('config/*.urdf') + glob('config/*.json')),
        (f'share/{PACKAGE}/config/scenarios', glob('config/scenarios/*.yaml')),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='dual_space_controller maintainers',
    maintainer_email='maintainers@users.noreply.dualspacecontroller.example',
    description='Reach-then-see dual task-space adaptive controller (ROS 2 Jazzy, Python).',
    license='Apache-2.0',
    tests_require=['pytest'],
    entry_points={'console_scripts': [f'{k} = {v}' for k, v in ENTRY_POINTS.items()]},
)
