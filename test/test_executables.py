"""What `ros2 run PKG EXE` and share/ lookups find in the built workspace.

There is no `ros2` CLI on PyPI. `ros2 run` resolves ``<ament index prefix of PKG>/lib/PKG/EXE``,
so that resolution is tested here with ament_index_python, for every console_script that the
packages' setup.py files declare (read the way colcon reads them: distutils' run_setup).
"""

import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from ament_index_python.packages import (
    get_package_prefix,
    get_package_share_directory,
    get_packages_with_prefixes,
)

from background_job import BackgroundJob

REPO_ROOT = Path(__file__).resolve().parents[1]
PYTHON_PACKAGES = ['ebike_abs_plant', 'ebike_abs_controller', 'ebike_abs_tuner']
ALL_PACKAGES = ['ebike_abs_msgs', *PYTHON_PACKAGES]
BUILD_TIMEOUT_S = 600.0

_READ_SETUP = """
import json, sys
from distutils.core import run_setup
dist = run_setup('setup.py', script_args=('--dry-run',), stop_after='config')
json.dump({'entry_points': dist.entry_points or {}, 'data_files': dist.data_files or []},
          sys.stdout)
"""


def read_setup(package: str) -> dict:
    """Return entry_points and data_files of src/<package>/setup.py, evaluated like colcon does."""
    # setuptools must be imported before distutils (as colcon does)
    code = 'import setuptools\n' + _READ_SETUP
    done = subprocess.run(
        [sys.executable, '-c', code],
        cwd=REPO_ROOT / 'src' / package,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 0, f'src/{package}/setup.py failed:\n{done.stderr}'
    return json.loads(done.stdout)


@pytest.fixture(scope='module')
def setup_data() -> dict:
    return {package: read_setup(package) for package in PYTHON_PACKAGES}


def console_scripts(entry_points: dict) -> dict:
    """Return {executable name: 'module:function'} of the console_scripts entry points."""
    scripts = {}
    for spec in entry_points.get('console_scripts', []):
        name, _, target = spec.partition('=')
        scripts[name.strip()] = target.strip()
    return scripts


@pytest.mark.parametrize('package', ALL_PACKAGES)
def test_package_is_in_the_ament_index(package):
    prefixes = get_packages_with_prefixes()
    assert package in prefixes, (
        f'{package} not in AMENT_PREFIX_PATH: is install/setup.bash sourced?'
    )
    prefix = Path(get_package_prefix(package))
    assert prefix == REPO_ROOT / 'install' / package, (
        f'{package} found at {prefix}, not this workspace'
    )
    share = Path(get_package_share_directory(package))
    assert (share / 'package.xml').is_file()


@pytest.mark.parametrize('package', PYTHON_PACKAGES)
def test_executable_directory_exists(package):
    lib = Path(get_package_prefix(package)) / 'lib' / package
    assert lib.is_dir(), f'{lib} missing: `ros2 run {package} ...` would find nothing'


@pytest.mark.parametrize('package', PYTHON_PACKAGES)
def test_setup_cfg_installs_scripts_where_ros2_run_looks(package):
    setup_cfg = (REPO_ROOT / 'src' / package / 'setup.cfg').read_text()
    assert f'script_dir=$base/lib/{package}' in setup_cfg.replace(' ', '')
    assert f'install_scripts=$base/lib/{package}' in setup_cfg.replace(' ', '')


def test_every_declared_console_script_resolves_like_ros2_run(setup_data):
    """Each console_script is an executable at <ament prefix>/lib/<pkg>/<exe>."""
    problems = []
    checked = 0
    for package, data in setup_data.items():
        for name, target in console_scripts(data['entry_points']).items():
            checked += 1
            path = Path(get_package_prefix(package)) / 'lib' / package / name
            if not path.is_file():
                problems.append(f'{package} {name} ({target}): {path} missing, rebuild?')
                continue
            if not os.access(path, os.X_OK):
                problems.append(f'{package} {name}: {path} is not executable')
                continue
            first_line = path.read_text().splitlines()[0]
            interpreter = first_line.removeprefix('#!').split()[0]
            if not first_line.startswith('#!') or not os.access(interpreter, os.X_OK):
                problems.append(f'{package} {name}: bad interpreter line {first_line!r}')
    assert not problems, '\n'.join(problems)
    # zero declared executables is fine for now; the checks above then cover the layout only
    print(f'{checked} console_scripts resolved')


def test_installed_executables_are_all_declared(setup_data):
    """Nothing stale: lib/<pkg> holds only executables that setup.py still declares."""
    stale = []
    for package, data in setup_data.items():
        lib = Path(get_package_prefix(package)) / 'lib' / package
        declared = set(console_scripts(data['entry_points']))
        for path in sorted(lib.iterdir()) if lib.is_dir() else []:
            if path.is_file() and path.name not in declared:
                stale.append(str(path))
    assert not stale, f'installed but no longer declared (make clean && make build): {stale}'


def test_config_files_install_from_the_repository_config(setup_data):
    """share/<pkg>/config/* are the files of config/ at the repository root (one source)."""
    checked = 0
    for package, data in setup_data.items():
        share = Path(get_package_share_directory(package))
        targets = {dest: files for dest, files in data['data_files']}
        config_files = targets.get(f'share/{package}/config', [])
        assert config_files, f'{package} installs no config files'
        for listed in config_files:
            assert listed.startswith('config/'), f'{package}: {listed} is not under config/'
            source = REPO_ROOT / listed
            installed = share / 'config' / Path(listed).name
            assert source.is_file(), (
                f'{package} lists {listed}, missing from {REPO_ROOT / "config"}'
            )
            assert installed.is_file(), f'{installed} not installed (make build)'
            assert installed.read_bytes() == source.read_bytes(), (
                f'{installed} differs from {source}'
            )
            checked += 1
    assert checked > 0


def test_package_config_dirs_point_at_the_repository_config():
    for package in PYTHON_PACKAGES:
        link = REPO_ROOT / 'src' / package / 'config'
        assert link.is_symlink(), f'{link} must be a symlink to ../../config'
        assert link.resolve() == (REPO_ROOT / 'config').resolve()


@pytest.mark.parametrize('package', PYTHON_PACKAGES)
def test_missing_config_file_fails_the_build(tmp_path, package):
    """setup.py stops (as colcon runs it) when a config file it lists does not exist."""
    copy = tmp_path / package
    copy.mkdir()
    for name in ('setup.py', 'setup.cfg', 'package.xml'):
        (copy / name).write_bytes((REPO_ROOT / 'src' / package / name).read_bytes())
    (copy / 'config').mkdir()  # an empty config/: every listed file is missing
    done = subprocess.run(
        [sys.executable, '-c', 'import setuptools\n' + _READ_SETUP],
        cwd=copy,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode != 0, 'setup.py accepted a missing config file'
    assert 'config files listed in setup.py do not exist' in done.stderr


class InstallElsewhere:
    """colcon builds of the Python packages into other build/install bases, in the background.

    Both variants (copy and ``--symlink-install``) build one after the other in one
    :class:`BackgroundJob`, started when pytest has collected this module (``conftest.py`` calls
    :func:`start_background_build`), so they overlap the single-threaded tests before them.
    """

    VARIANTS = {'copy': [], 'symlink': ['--symlink-install']}

    def __init__(self, colcon: str) -> None:
        self._job = BackgroundJob('ebike_abs_install_elsewhere_')
        self.base = self._job.directory
        commands = []
        for variant, options in self.VARIANTS.items():
            (self.base / variant).mkdir()
            command = [
                colcon,
                '--log-base',
                str(self.base / variant / 'log'),
                'build',
                '--base-paths',
                *(str(REPO_ROOT / 'src' / package) for package in PYTHON_PACKAGES),
                '--build-base',
                str(self.base / variant / 'build'),
                '--install-base',
                str(self.base / variant / 'install'),
                '--event-handlers',
                'console_direct-',
                *options,
            ]
            # each in its own directory: nothing may be written beside its three bases
            commands.append(
                f'cd {shlex.quote(str(self.base / variant))} && {shlex.join(command)}'
                f' > {shlex.quote(str(self.base / (variant + ".log")))} 2>&1;'
                f' echo $? > {shlex.quote(str(self.base / (variant + ".code")))}'
            )
        self._job.start('\n'.join(commands))

    def wait(self, variant: str) -> Path:
        """The directory holding ``variant``'s bases, once its build has ended (asserted ok)."""
        self._job.wait(BUILD_TIMEOUT_S)
        log = self.base / f'{variant}.log'
        code = (self.base / f'{variant}.code').read_text().strip()
        assert code == '0', f'colcon build failed:\n{log.read_text()}'
        return self.base / variant


_builds: InstallElsewhere | None = None


def start_background_build() -> InstallElsewhere:
    """Start the install-elsewhere builds once per session (see :class:`InstallElsewhere`)."""
    global _builds
    if _builds is None:
        colcon = shutil.which('colcon')
        assert colcon, 'colcon not on PATH: is install/setup.bash sourced?'
        _builds = InstallElsewhere(colcon)
    return _builds


@pytest.mark.parametrize('symlink', [False, True], ids=['copy', 'symlink'])
def test_install_elsewhere_puts_config_and_scripts_in_place(setup_data, symlink):
    """A build into other build/install bases, with and without --symlink-install, installs the
    config files and executables, and writes nothing outside its build, install and log bases."""
    tmp_path = start_background_build().wait('symlink' if symlink else 'copy')
    for package, data in setup_data.items():
        prefix = tmp_path / 'install' / package
        assert (prefix / 'lib' / package).is_dir()
        for name in console_scripts(data['entry_points']):
            assert os.access(prefix / 'lib' / package / name, os.X_OK), f'{package} {name}'
        config_files = dict(data['data_files'])[f'share/{package}/config']
        for listed in config_files:
            installed = prefix / 'share' / package / 'config' / Path(listed).name
            assert installed.is_file(), f'{installed} not installed'
            assert installed.is_symlink() == symlink
            assert installed.read_bytes() == (REPO_ROOT / listed).read_bytes()
    # '../../config' data_files made --symlink-install create <build base>/../config/*
    assert sorted(p.name for p in tmp_path.iterdir()) == ['build', 'install', 'log']
