"""Console entry points that import their node module only when called.

Importing a node (rclpy, numpy, numba, the compiled cores) takes seconds; a Ctrl-C in that time
would print a traceback from deep inside an import. These entry points import the module inside
a ``try`` and turn that Ctrl-C into one line and exit code 130. This module imports nothing
heavy itself.
"""

from __future__ import annotations

import importlib
import sys

EXIT_INTERRUPTED = 130  # as ebike_abs_controller.node_params.EXIT_INTERRUPTED


def skip_numba_blas_probe() -> None:
    """Let numba find no BLAS, which saves a node about 0.7 s of CPU at start-up.

    On its first compile or cache load numba imports ``scipy.linalg.cython_blas`` to see whether
    ``np.dot`` and ``np.linalg`` can be compiled. No core of this project calls them, so a node
    process marks that module absent before anything imports numba (a graph episode starts four
    or five nodes at once, on 2 cores). Not done where scipy is loaded already; in such a process
    ``scipy.linalg`` would not import.
    """
    if 'scipy' not in sys.modules:
        sys.modules.setdefault('scipy.linalg.cython_blas', None)


def run_main(module_name: str, program: str) -> int:
    """Import ``module_name`` and return its ``main()``; a Ctrl-C while importing gives 130.

    For node processes only (console scripts): see :func:`skip_numba_blas_probe`.
    """
    skip_numba_blas_probe()
    try:
        module = importlib.import_module(module_name)
    except KeyboardInterrupt:
        print(f'[{program}] interrupted while starting', file=sys.stderr)
        return EXIT_INTERRUPTED
    return module.main()


def cbm() -> int:
    """``ros2 run ebike_abs_controller cbm``."""
    return run_main('ebike_abs_controller.cbm_node', 'cbm')


def reference_controller() -> int:
    """``ros2 run ebike_abs_controller reference_controller``."""
    return run_main('ebike_abs_controller.reference_controller_node', 'reference_controller')
