"""Compile the numba kernels the suite needs into the on-disk cache, in a process of its own.

With an empty cache (CI: a clean machine; here: after any source edit, see ``jit.py``) the
kernels cost some two minutes of CPU to compile: the batch runner's, the supply bound's and
those each node compiles in its constructor. ``conftest.py`` starts this script when pytest has
collected a whole suite, and orders the modules that need no kernel first, so the compiling
runs on the second core while those tests run on the first instead of adding to them. A test
that needs a kernel before it is cached compiles it itself, as without this script: the results
never depend on it, only the run time does.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from ament_index_python.packages import get_package_prefix

from ebike_abs_controller.controller import load_controller_settings
from ebike_abs_tuner.batch_runner import BatchRunner
from ebike_abs_tuner.supply_bound import supply_bound

# in the order the suite first needs them (after its kernel-free modules)
NODE_EXECUTABLES = (
    ('ebike_abs_plant', 'plant'),
    ('ebike_abs_plant', 'wheel_speed_sensor'),
    ('ebike_abs_plant', 'valve_actuator'),
    ('ebike_abs_controller', 'cbm'),
    ('ebike_abs_controller', 'reference_controller'),
)
CHECK_TIMEOUT_S = 600.0


def warm_batch_runner() -> None:
    """One short episode of every controller kind, with and without traces."""
    runner = BatchRunner()
    scenario = runner.model.simulation.default_scenario.with_changes(max_duration_s=0.05)
    settings = load_controller_settings(surface=scenario.surface)
    kinds = ('none', 'cbm', 'bangbang', 'oracle')
    params = [settings.controller_params(kind) for kind in kinds]
    runner.run([scenario] * len(kinds), params)
    runner.run([scenario] * len(kinds), params, record=True)


def warm_nodes() -> None:
    """Each node executable with ``--check-config``: its constructor compiles its kernels."""
    for package, executable in NODE_EXECUTABLES:
        path = Path(get_package_prefix(package)) / 'lib' / package / executable
        subprocess.run(
            [str(path), '--check-config'],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            timeout=CHECK_TIMEOUT_S,
            check=False,
        )


def warm_supply_bound() -> None:
    """The supply bound's kernel, on the default scenario cut short."""
    runner = BatchRunner()
    supply_bound(
        runner, [runner.model.simulation.default_scenario.with_changes(max_duration_s=0.05)]
    )


def main() -> int:
    warm_batch_runner()
    warm_nodes()
    warm_supply_bound()
    return 0


if __name__ == '__main__':
    sys.exit(main())
