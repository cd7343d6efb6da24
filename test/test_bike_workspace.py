"""A bike's workspace: only ``config/``, ``ebike_abs_msgs`` and ``ebike_abs_controller``.

The three are copied into a temporary workspace and built there afresh with colcon (the venv as
the underlay, as ``make build`` does), and that workspace's ``cbm`` executable is run with neither
``ebike_abs_plant`` nor ``ebike_abs_tuner`` importable: it must start, declare its parameters,
answer a WheelSpeed sample with a ValveCommand and exit cleanly on SIGINT. This is what the README
section "Deploying on a bike" tells a user to do.

One build of the message package (the slow part, about 1-4 min on 2 shared cores) serves every
test of this module; it starts in the background as soon as pytest has collected the tests.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest
from rcl_interfaces.srv import ListParameters
from rclpy.qos import qos_profile_sensor_data

from background_job import BackgroundJob
from ebike_abs_controller.node_params import seconds_stamp
from ebike_abs_msgs.msg import ValveCommand, WheelSpeed
from ros_helpers import spin_until

REPO_ROOT = Path(__file__).resolve().parents[1]
BIKE_PACKAGES = ('ebike_abs_msgs', 'ebike_abs_controller')
SIMULATION_PACKAGES = ('ebike_abs_plant', 'ebike_abs_tuner')
VENV = Path(sys.prefix)
BUILD_TIMEOUT_S = 900.0
START_TIMEOUT_S = 120.0  # a fresh numba compile of the controller kernel included
# variables of this process's ROS environment (the sourced development workspace, and the ROS
# wheels' library-path re-exec guard, ros_wheels_bootstrapper): the bike shell starts without them
WORKSPACE_VARIABLES = (
    'AMENT_PREFIX_PATH',
    'CMAKE_PREFIX_PATH',
    'COLCON_PREFIX_PATH',
    'PYTHONPATH',
    'LD_LIBRARY_PATH',
    '_ROS_WHEELS_BOOTSTRAP_COMPLETE',
)


def bike_shell_environment() -> dict[str, str]:
    """This process's environment without any trace of the development workspace."""
    environment = {
        name: value for name, value in os.environ.items() if name not in WORKSPACE_VARIABLES
    }
    environment['PATH'] = os.pathsep.join(
        entry
        for entry in os.environ['PATH'].split(os.pathsep)
        if not entry.startswith(str(REPO_ROOT / 'install'))
    )
    environment['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    return environment


def run_sourced(script: str, setup: Path, cwd: Path, timeout_s: float):
    """Run bash ``script`` after sourcing ``setup`` in the bike shell environment."""
    return subprocess.run(
        ['bash', '-c', f'set +u; source {setup} && set -u && {script}'],
        cwd=cwd,
        env=bike_shell_environment(),
        capture_output=True,
        text=True,
        timeout=timeout_s,
        check=False,
    )


class BackgroundBuild:
    """The bike workspace's colcon build, running in the background (:class:`BackgroundJob`).

    Started when pytest has collected this module's tests (``conftest.py`` calls
    :func:`start_background_build`), so the build (minutes on 2 cores, mostly cmake and gcc)
    overlaps the single-threaded tests before it; the fixture waits for it.
    """

    def __init__(self) -> None:
        assert (VENV / 'local_setup.bash').is_file(), f'{VENV} is not the bootstrapped venv'
        self._job = BackgroundJob('ebike_abs_bike_ws_')
        self.workspace = self._job.directory
        copy_bike_sources(self.workspace)
        self._job.start(
            f'set +u; source {VENV / "local_setup.bash"} && set -u && '
            'colcon build --event-handlers console_direct- --cmake-args -DBUILD_TESTING=OFF',
            env=bike_shell_environment(),
        )

    def wait(self) -> Path:
        """The built workspace, once the build has succeeded."""
        code = self._job.wait(BUILD_TIMEOUT_S)
        assert code == 0, f'colcon build failed:\n{self._job.log_path.read_text()[-4000:]}'
        return self.workspace

    def stop(self) -> None:
        """Kill a build still running (an interrupted session) and remove the workspace."""
        self._job.stop()


_build: BackgroundBuild | None = None


def start_background_build() -> BackgroundBuild:
    """Start the bike workspace's build once per session (see :class:`BackgroundBuild`)."""
    global _build
    if _build is None:
        _build = BackgroundBuild()
    return _build


@pytest.fixture(scope='module')
def bike_workspace() -> Iterator[Path]:
    """A freshly built workspace of config/ and the two bike packages (copies, not links)."""
    build = start_background_build()
    try:
        yield build.wait()
    finally:
        build.stop()


def copy_bike_sources(workspace: Path) -> None:
    """Copy config/ and the bike packages into ``workspace``."""
    shutil.copytree(REPO_ROOT / 'config', workspace / 'config')
    for package in BIKE_PACKAGES:
        # symlinks=True keeps the package's relative config -> ../../config link
        shutil.copytree(
            REPO_ROOT / 'src' / package,
            workspace / 'src' / package,
            symlinks=True,
            ignore=shutil.ignore_patterns('__pycache__'),
        )


def test_bike_workspace_holds_only_the_bike_packages(bike_workspace):
    built = sorted(path.name for path in (bike_workspace / 'install').iterdir() if path.is_dir())
    assert built == sorted(BIKE_PACKAGES)
    share = bike_workspace / 'install' / 'ebike_abs_controller' / 'share' / 'ebike_abs_controller'
    for name in ('bike.yaml', 'tyres.yaml', 'cbm_gains.yaml', 'cbm.params.yaml'):
        installed = share / 'config' / name
        assert installed.is_file() and not installed.is_symlink(), installed
        assert installed.read_bytes() == (REPO_ROOT / 'config' / name).read_bytes()


def test_simulation_packages_are_not_importable_on_the_bike(bike_workspace):
    check = '; '.join(
        f'print("{name}", importlib.util.find_spec("{name}") is not None)'
        for name in (*BIKE_PACKAGES, *SIMULATION_PACKAGES)
    )
    done = run_sourced(
        f"python -c 'import importlib.util; {check}'",
        bike_workspace / 'install' / 'setup.bash',
        bike_workspace,
        60.0,
    )
    assert done.returncode == 0, done.stderr
    found = dict(line.split() for line in done.stdout.splitlines())
    assert found == {
        'ebike_abs_msgs': 'True',
        'ebike_abs_controller': 'True',
        'ebike_abs_plant': 'False',
        'ebike_abs_tuner': 'False',
    }


def test_bike_cbm_starts_answers_and_stops_on_sigint(bike_workspace, make_node, ros_executor):
    namespace = f'/bike_ws_{os.getpid()}'
    executable = bike_workspace / 'install/ebike_abs_controller/lib/ebike_abs_controller/cbm'
    assert os.access(executable, os.X_OK), executable
    process = subprocess.Popen(
        [
            'bash',
            '-c',
            f'set +u; source {bike_workspace}/install/setup.bash && set -u && '
            f'exec {executable} --ros-args -r __ns:={namespace} -p use_sim_time:=false '
            '-p surface:=wet -p sensor_timeout_s:=5.0',
        ],
        cwd=bike_workspace,
        env=bike_shell_environment(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        peer = make_node('bike_ws_peer', namespace=namespace)
        publisher = peer.create_publisher(WheelSpeed, 'wheel/speed', qos_profile_sensor_data)
        commands: list[ValveCommand] = []
        peer.create_subscription(ValveCommand, 'abs/valve_command', commands.append, 10)
        parameters = peer.create_client(ListParameters, f'{namespace}/cbm/list_parameters')

        def started() -> bool:
            assert process.poll() is None, f'cbm exited at start-up:\n{process.communicate()}'
            return parameters.service_is_ready() and publisher.get_subscription_count() > 0

        assert spin_until(ros_executor, started, START_TIMEOUT_S), 'cbm did not come up'
        future = parameters.call_async(ListParameters.Request())
        assert spin_until(ros_executor, future.done, 10.0), 'no answer from list_parameters'
        declared = set(future.result().result.names)
        expected = {'surface', 'k1_mps2', 'k3_mps2', 'release_delay_s', 'sensor_timeout_s'}
        assert expected <= declared, f'missing parameters: {expected - declared}'

        sample = WheelSpeed(step=1, wheel_speed_radps=19.7, valid=True)
        sample.header.stamp = seconds_stamp(1.0)
        sample.header.frame_id = 'front_wheel'

        def answered() -> bool:
            publisher.publish(sample)  # best effort: resend until the command comes
            return any(command.step == 1 for command in commands)

        assert spin_until(ros_executor, answered, 10.0, step_s=0.1), 'no ValveCommand'
        command = next(command for command in commands if command.step == 1)
        assert command.header.stamp == sample.header.stamp
        assert command.command == ValveCommand.APPLY  # steady wheel: plain braking
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
        try:
            stdout, stderr = process.communicate(timeout=15.0)
        except subprocess.TimeoutExpired:
            process.kill()
            stdout, stderr = process.communicate()
    assert process.returncode == 0, f'exit code {process.returncode}:\n{stdout}\n{stderr}'
    assert 'Traceback' not in stderr + stdout, stderr
