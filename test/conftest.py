"""Shared pytest set-up of the ebike-abs tests (launch-free, real rclpy).

DDS stays on this machine: ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST is forced here, at import, before
any test or plugin initialises rclpy. Each test run, and each pytest-xdist worker of it, also
gets a ROS domain of its own (unless ROS_DOMAIN_ID is set already), so tests do not hear a demo,
another run or the other worker on the same host.

Fixtures for other test modules:

- ``ros_context``: a private, initialised ``rclpy.Context``, shut down after the test.
- ``ros_executor``: a SingleThreadedExecutor bound to ``ros_context`` (an EventsExecutor, the
  nodes' own, with ``@pytest.mark.parametrize('ros_executor', ['events'], indirect=True)``).
- ``make_node``: ``make_node('name', **node_kwargs)`` creates a Node in ``ros_context``, adds it to
  ``ros_executor`` and destroys it after the test.
- ``repo_root``: the repository root (a ``pathlib.Path``).

Helpers such as ``spin_until(executor, predicate, timeout_s)`` live in ``ros_helpers.py``.
"""

import os

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'


_CHOSEN_ENV = 'EBIKE_ABS_TEST_ROS_DOMAIN_ID'  # the domain this file chose


def _domain_id() -> int:
    """A ROS domain of this test run's own: per pytest-xdist worker, else per process (1-100)."""
    worker = os.environ.get('PYTEST_XDIST_WORKER')  # gw0, gw1, ... in a pytest-xdist worker
    if worker is None:
        return 1 + os.getpid() % 100
    workers = int(os.environ['PYTEST_XDIST_WORKER_COUNT'])
    run = int(os.environ['PYTEST_XDIST_TESTRUNUID'][:8], 16)  # the same in every worker
    return 1 + (run % (100 // workers)) * workers + int(worker.removeprefix('gw'))


# a domain chosen here is marked: pytest-xdist workers inherit the main process's environment,
# and must choose their own instead of sharing its domain (a ROS_DOMAIN_ID of the user is kept)
if os.environ.get('ROS_DOMAIN_ID') in (None, os.environ.get(_CHOSEN_ENV)):
    os.environ['ROS_DOMAIN_ID'] = os.environ[_CHOSEN_ENV] = str(_domain_id())

import subprocess  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.experimental import EventsExecutor  # noqa: E402
from rclpy.node import Node  # noqa: E402

from ros_helpers import private_context  # noqa: E402

REPO_ROOT = Path(__file__).resolve().parents[1]
WARM_UP_TIMEOUT_S = 900.0


@pytest.fixture(scope='session')
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture
def ros_context():
    with private_context() as context:
        yield context


@pytest.fixture
def ros_executor(ros_context, request):
    """SingleThreadedExecutor, or the nodes' EventsExecutor with ``indirect`` param 'events'."""
    kind = getattr(request, 'param', 'single_threaded')
    executor = (EventsExecutor if kind == 'events' else SingleThreadedExecutor)(context=ros_context)
    try:
        yield executor
    finally:
        executor.shutdown(timeout_sec=1.0)


@pytest.fixture
def make_node(ros_context, ros_executor):
    nodes = []

    def factory(name: str, **kwargs) -> Node:
        node = Node(name, context=ros_context, **kwargs)
        nodes.append(node)
        ros_executor.add_node(node)
        return node

    try:
        yield factory
    finally:
        for node in reversed(nodes):
            ros_executor.remove_node(node)
            node.destroy_node()


@pytest.fixture
def quick_ga_config(repo_root, tmp_path) -> Path:
    """config/ga.yaml with small scenario splits (6 train, 4 + flat and 1 seed per acceptance
    class test scenarios per surface): for tests of the tuning procedure, not of its results."""
    import yaml

    data = yaml.safe_load((repo_root / 'config' / 'ga.yaml').read_text())
    data['scenarios']['train']['per_surface'] = 6
    data['scenarios']['test']['per_surface'] = 4
    data['scenarios']['test']['acceptance_seeds'] = 1
    path = tmp_path / 'ga.quick.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def pytest_sessionstart(session: pytest.Session) -> None:
    """Under pytest-xdist, compile the numba kernels once before the workers start.

    ``numba_warm_up.py``'s two sets run side by side (one per core); without this, with an empty
    cache, both workers compile the same kernels, each for itself, when their tests first need
    them. A warm-up that fails is reported and the tests go on (they compile what they need).
    """
    if os.environ.get('PYTEST_XDIST_WORKER') is not None or not session.config.getoption(
        'numprocesses', None
    ):
        return
    script = Path(__file__).with_name('numba_warm_up.py')
    processes = {
        name: subprocess.Popen(
            [sys.executable, str(script), name],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for name in ('batch', 'nodes')
    }
    for name, process in processes.items():
        output, _ = process.communicate(timeout=WARM_UP_TIMEOUT_S)
        if process.returncode != 0:
            print(f'numba warm-up {name!r} failed ({process.returncode}):\n{output[-2000:]}')


def pytest_collection_finish(session: pytest.Session) -> None:
    """Start the background work of the collected test modules (``start_background_build``).

    test_bike_workspace.py and test_executables.py build workspaces with colcon (minutes, in
    processes of their own): they start now and overlap the tests before them instead of adding
    to them. Under pytest-xdist the other worker's tests overlap them instead.
    """
    if os.environ.get('PYTEST_XDIST_WORKER') is not None:
        return  # every worker collects every test: the fixtures start the builds where they run
    modules = {item.module for item in session.items if getattr(item, 'module', None)}
    for module in sorted(modules, key=lambda module: module.__name__):
        start = getattr(module, 'start_background_build', None)
        if start is not None:
            start()
