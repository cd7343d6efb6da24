"""Build script of the ebike_abs_plant ament_python package."""

from pathlib import Path

from setuptools import find_packages, setup

package_name = 'ebike_abs_plant'
# The model parameters have one home, the repository's config/ directory. This package's
# config/ is a symlink to it (../../config), so the same relative paths work in the source tree
# and in colcon's build tree, with and without --symlink-install. Each package installs the files
# it owns into share/<package>/config; a listed file that does not exist stops the build.
config_files = [
    'config/' + name
    for name in (
        'road.yaml',
        'sensor.yaml',
        'valves.yaml',
        'simulation.yaml',
        'plant.params.yaml',
        'wheel_speed_sensor.params.yaml',
        'valve_actuator.params.yaml',
    )
]
missing = [f for f in config_files if not Path(f).is_file()]
if missing:
    raise FileNotFoundError(
        f'{package_name}: config files listed in setup.py do not exist: {" ".join(missing)} '
        f'(config/ resolves to {Path("config").resolve()}: the repository root config/)'
    )

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', config_files),
        # lib/<package> holds the executables `ros2 run` finds; create it even before there are any
        ('lib/' + package_name, []),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ebike-abs maintainers',
    maintainer_email='maintainers@ebike-abs.invalid',
    description='Simulated e-bike braking hardware: plant, wheel-speed sensor, valve actuator',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
            'plant = ebike_abs_plant.entry_points:plant',
            'wheel_speed_sensor = ebike_abs_plant.entry_points:wheel_speed_sensor',
            'valve_actuator = ebike_abs_plant.entry_points:valve_actuator',
            'simulated_bike = ebike_abs_plant.entry_points:simulated_bike',
        ],
    },
)
