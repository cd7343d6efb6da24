"""Pacejka Magic Formula longitudinal tyre force (thesis eq. 2.13, table 2.2).

``F_x = F_z D sin(C arctan(B k - E (B k - arctan(B k))))`` with the slip ``k`` negative when
braking, so the braking force is negative too.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.config import ConfigError, bounded, config_path, from_mapping, load_yaml
from ebike_abs_controller.jit import njit

PACKAGE = 'ebike_abs_controller'
SURFACES = ('dry', 'wet', 'snow', 'ice')

# indices into TyreCoefficients.as_array()
T_B = 0
T_C = 1
T_D = 2
T_E = 3


@dataclass(frozen=True)
class TyreCoefficients:
    """Magic Formula coefficients: stiffness B, shape C, peak D, curvature E (dimensionless)."""

    B: float = bounded(0.0, strict_min=True)  # noqa: N815 (Pacejka's names)
    C: float = bounded(0.0, strict_min=True)  # noqa: N815
    D: float = bounded(0.0, strict_min=True)  # noqa: N815
    E: float = bounded(None, 1.0)  # noqa: N815

    def as_array(self) -> np.ndarray:
        """Coefficients as a float64 vector (B, C, D, E) of shape (4,)."""
        return np.array([self.B, self.C, self.D, self.E])

    def peak(self) -> tuple[float, float]:
        """Braking slip (negative) and force coefficient F_x/F_z (negative) at the force peak."""
        return _peak(self)


@functools.lru_cache(maxsize=64)
def _peak(tyre: TyreCoefficients) -> tuple[float, float]:
    """:meth:`TyreCoefficients.peak` on a 5e-6 slip grid, once per coefficient set.

    ~20 ms each, and every settings load asks for every surface's peak.
    """
    slips = np.linspace(-1.0, 0.0, 200001)
    mu = friction_coefficient_array(slips, tyre.as_array())
    index = int(np.argmin(mu))
    return float(slips[index]), float(mu[index])


def load_tyre_table(path: str | Path | None = None) -> dict[str, TyreCoefficients]:
    """Load the per-surface coefficient table (default: the installed ``config/tyres.yaml``)."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'tyres.yaml')
    data = load_yaml(path)
    surfaces = data.get('surfaces')
    if not isinstance(surfaces, dict) or not surfaces:
        raise ConfigError(f'{path}: expected a non-empty mapping "surfaces"')
    return {
        name: from_mapping(TyreCoefficients, coefficients, f'{path}:surfaces.{name}')
        for name, coefficients in surfaces.items()
    }


def tyre_for_surface(surface: str, table: dict[str, TyreCoefficients]) -> TyreCoefficients:
    """Coefficients of ``surface``, with an error naming the known surfaces otherwise."""
    try:
        return table[surface]
    except KeyError:
        raise ConfigError(f'unknown surface {surface!r}; known: {sorted(table)}') from None


@njit
def friction_coefficient(slip: float, tyre: np.ndarray) -> float:
    """F_x / F_z of eq. 2.13 for one slip value; ``tyre`` is (B, C, D, E)."""
    b_slip = tyre[T_B] * slip
    return tyre[T_D] * math.sin(
        tyre[T_C] * math.atan(b_slip - tyre[T_E] * (b_slip - math.atan(b_slip)))
    )


@njit
def friction_and_slope(slip: float, tyre: np.ndarray) -> tuple[float, float]:
    """F_x / F_z of eq. 2.13 and its analytic slope d(F_x / F_z)/d(slip) for one slip value.

    The two share their arc tangents, so the plant's integrator, which needs both at every step,
    pays for them once; the value is bit for bit :func:`friction_coefficient`'s.
    """
    b, c, d, e = tyre[T_B], tyre[T_C], tyre[T_D], tyre[T_E]
    b_slip = b * slip
    inner = b_slip - e * (b_slip - math.atan(b_slip))
    d_inner = b - e * (b - b / (1.0 + b_slip * b_slip))
    phase = c * math.atan(inner)
    return d * math.sin(phase), d * math.cos(phase) * c * d_inner / (1.0 + inner * inner)


@njit
def friction_coefficient_array(slips: np.ndarray, tyre: np.ndarray) -> np.ndarray:
    """Vectorised :func:`friction_coefficient`: slips of shape (K,) to F_x/F_z of shape (K,)."""
    out = np.empty(slips.size)
    for k in range(slips.size):
        out[k] = friction_coefficient(slips[k], tyre)
    return out
