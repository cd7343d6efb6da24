"""The one JIT decorator of the numerical cores.

All cores are written as plain Python loops over episodes ``i in range(N)`` on float64 arrays and
compiled with numba, so that a node (N = 1) and the batch runner (N = population) run the very same
machine code. ``EBIKE_ABS_NO_JIT=1`` runs them as plain Python (slow; for debugging).

Compiled code is cached on disk. numba checks a cached function against its own source file only,
not against the functions it calls from other files, so an edited callee could leave a stale
caller in the cache. The cache therefore lives in a directory named after a hash of every source
file of the project's packages (``$EBIKE_ABS_NUMBA_CACHE``, default
``~/.cache/ebike_abs/numba``, then ``<hash>/``): any change to any core starts a fresh cache.
An explicit ``NUMBA_CACHE_DIR`` is respected as it is.
"""

import hashlib
import importlib.util
import os
from pathlib import Path

import numba

JIT_DISABLED = os.environ.get('EBIKE_ABS_NO_JIT') == '1'
PACKAGES = ('ebike_abs_plant', 'ebike_abs_controller', 'ebike_abs_tuner')


def source_hash() -> str:
    """Hash of the Python sources of the project's installed packages (16 hex digits)."""
    digest = hashlib.sha256()
    for package in PACKAGES:
        spec = importlib.util.find_spec(package)
        if spec is None or not spec.submodule_search_locations:
            continue
        for directory in spec.submodule_search_locations:
            for path in sorted(Path(directory).resolve().glob('*.py')):
                digest.update(path.name.encode())
                digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


def _use_versioned_cache() -> None:
    if 'NUMBA_CACHE_DIR' in os.environ:
        return
    base = os.environ.get('EBIKE_ABS_NUMBA_CACHE') or Path.home() / '.cache' / 'ebike_abs' / 'numba'
    directory = str(Path(base) / source_hash())
    os.environ['NUMBA_CACHE_DIR'] = directory
    numba.config.CACHE_DIR = directory


if not JIT_DISABLED:
    _use_versioned_cache()


def njit(function):
    """Compile ``function`` in nopython mode with an on-disk cache (identity when disabled)."""
    if JIT_DISABLED:
        return function
    return numba.njit(cache=True, nogil=True)(function)


def njit_parallel(function):
    """Like :func:`njit`, with ``numba.prange`` loops spread over the machine's cores."""
    if JIT_DISABLED:
        return function
    return numba.njit(cache=True, nogil=True, parallel=True)(function)


prange = range if JIT_DISABLED else numba.prange
