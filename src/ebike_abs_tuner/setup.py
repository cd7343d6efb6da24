"""Build script of the ebike_abs_tuner ament_python package."""

from pathlib import Path

from setuptools import find_packages, setup

package_name = 'ebike_abs_tuner'
# The model parameters have one home, the workspace's config/ directory; each package installs
# the files it owns into share/<package>/config.
config_dir = Path('..', '..', 'config')
config_files = [str(config_dir / name) for name in ('ga.yaml', 'scenarios.yaml',)]

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', [f for f in config_files if Path(f).exists()]),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='ebike-abs maintainers',
    maintainer_email='maintainers@ebike-abs.invalid',
    description='Episodes, GA tuner, recording, analysis and the braking_test main job',
    license='Apache-2.0',
    extras_require={'test': ['pytest']},
    entry_points={
        'console_scripts': [
        ],
    },
)
