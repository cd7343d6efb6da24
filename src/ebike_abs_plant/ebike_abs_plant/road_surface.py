"""Road surface along the road: which tyre coefficients act at the front contact (μ-jumps).

A scenario starts on its ``surface`` and may change surface at given positions (``mu_jumps``:
``((x_m, surface), ...)``, x increasing, > 0). Each episode gets a table of segments, one
structured record per surface (:data:`SURFACE_SEGMENT_DTYPE`): where it starts, its Magic Formula
coefficients (B, C, D, E of eq. 2.13, ``config/tyres.yaml``) and its peak friction coefficient.
The plant picks the segment under the front contact at every integration substep
(:func:`segment_index`); the bike position x is the front contact's position. A change of surface
is a step in μ at that position: the tyre force follows it through the relaxed slip, whose state
is not reset (the slip is a property of the wheel, not of the road).

A batch holds an (N, S) table, S the most segments of any episode; the rows of an episode with
fewer segments are padded with segments starting at +inf, which are never reached.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.jit import njit
from ebike_abs_controller.tyre import SURFACES, TyreCoefficients

MAX_JUMP_POSITION_M = 10000.0
SURFACE_SEGMENT_DTYPE = np.dtype(
    [
        ('start_m', np.float64),  # the segment starts where the front contact reaches this x
        ('tyre', np.float64, (4,)),  # Magic Formula B, C, D, E (eq. 2.13)
        ('peak_friction', np.float64),  # peak of |F_x / F_z| over the slip
    ]
)

MuJumps = tuple[tuple[float, str], ...]


def parse_mu_jump(text: str) -> tuple[float, str]:
    """One ``X_M:SURFACE`` (e.g. ``4.0:ice``) as ``(4.0, 'ice')``; ConfigError naming it."""
    position, separator, surface = text.strip().partition(':')
    if not separator:
        raise ConfigError(f'mu jump {text!r}: expected X_M:SURFACE, e.g. 4.0:ice')
    try:
        position_m = float(position)
    except ValueError:
        raise ConfigError(f'mu jump {text!r}: position {position!r} is not a number') from None
    return position_m, surface.strip()


def parse_mu_jumps(text: str) -> MuJumps:
    """Comma-separated ``X_M:SURFACE`` items (empty: no jump), checked by :func:`check_mu_jumps`."""
    items = [item for item in text.split(',') if item.strip()]
    return check_mu_jumps(tuple(parse_mu_jump(item) for item in items))


def format_mu_jumps(jumps: MuJumps) -> str:
    """The inverse of :func:`parse_mu_jumps`: ``'2.0:ice,6.0:wet'``."""
    return ','.join(f'{position_m!r}:{surface}' for position_m, surface in jumps)


def check_mu_jumps(jumps: Iterable) -> MuJumps:
    """Validated μ-jumps as a tuple of ``(x_m, surface)``.

    Accepts pairs (``(4.0, 'ice')`` or ``[4.0, ice]`` from YAML) or ``'4.0:ice'`` strings. The
    positions must be finite, > 0 and strictly increasing, the surfaces known (``SURFACES``).
    """
    if isinstance(jumps, str):
        return parse_mu_jumps(jumps)
    result = []
    previous = 0.0
    for jump in jumps:
        if isinstance(jump, str):
            jump = parse_mu_jump(jump)
        if not isinstance(jump, Sequence) or len(jump) != 2:
            raise ConfigError(f'mu jump {jump!r}: expected (x_m, surface) or "x_m:surface"')
        position_m, surface = jump
        if isinstance(position_m, bool) or not isinstance(position_m, (int, float)):
            raise ConfigError(f'mu jump {jump!r}: position {position_m!r} is not a number')
        position_m = float(position_m)
        if not math.isfinite(position_m) or not 0.0 < position_m <= MAX_JUMP_POSITION_M:
            raise ConfigError(
                f'mu jump at {position_m!r} m: the position must be > 0 and at most '
                f'{MAX_JUMP_POSITION_M} m'
            )
        if position_m <= previous:
            raise ConfigError(
                f'mu jump at {position_m!r} m: positions must increase (previous {previous} m)'
            )
        if surface not in SURFACES:
            raise ConfigError(
                f'mu jump at {position_m} m: unknown surface {surface!r}; known: {list(SURFACES)}'
            )
        result.append((position_m, str(surface)))
        previous = position_m
    return tuple(result)


def surface_segments(
    surface: str,
    mu_jumps: MuJumps,
    table: Mapping[str, TyreCoefficients],
    width: int | None = None,
) -> np.ndarray:
    """Segments (width,) of one episode: ``surface`` from x = 0, then each jump's surface.

    ``width`` (default: the number of segments) pads with never-reached segments.
    """
    changes = ((0.0, surface), *mu_jumps)
    width = len(changes) if width is None else width
    if width < len(changes):
        raise ValueError(f'{len(changes)} segments do not fit in a width of {width}')
    segments = np.zeros(width, dtype=SURFACE_SEGMENT_DTYPE)
    segments['start_m'] = math.inf
    peaks: dict[str, float] = {}
    for j, (start_m, name) in enumerate(changes):
        try:
            tyre = table[name]
        except KeyError:
            raise ConfigError(f'unknown surface {name!r}; known: {sorted(table)}') from None
        if name not in peaks:
            peaks[name] = abs(tyre.peak()[1])
        segments[j]['start_m'] = start_m
        segments[j]['tyre'] = tyre.as_array()
        segments[j]['peak_friction'] = peaks[name]
    # the padding repeats the last surface (never reached: start +inf)
    for j in range(len(changes), width):
        segments[j]['tyre'] = segments[len(changes) - 1]['tyre']
        segments[j]['peak_friction'] = segments[len(changes) - 1]['peak_friction']
    return segments


def segment_table(
    episodes: Sequence[tuple[str, MuJumps]], table: Mapping[str, TyreCoefficients]
) -> np.ndarray:
    """(N, S) segments of N episodes given as ``(surface, mu_jumps)``."""
    width = max(1 + len(jumps) for _, jumps in episodes)
    return np.stack([surface_segments(s, jumps, table, width) for s, jumps in episodes])


@njit
def segment_index(segments, position_m: float) -> int:
    """Index of the segment of ``segments`` (S,) under the front contact at ``position_m``."""
    index = 0
    for j in range(1, segments.shape[0]):
        if segments[j].start_m <= position_m:
            index = j
        else:
            break
    return index
