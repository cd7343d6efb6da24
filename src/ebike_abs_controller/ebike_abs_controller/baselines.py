"""Reference controllers that are given the true slip (simulation only), for comparison with CBM.

* **none**: ABS off, always APPLY (the rider's lever pressure reaches the caliper); dispatched by
  :func:`ebike_abs_controller.controller.controller_step` without a kernel of its own.
* **bang-bang** (thesis eq. 2.17, ``dP/dt = -K sign(sigma_r - sigma)``, section 2.5): RELEASE while
  the slip is more negative than the reference ``sigma_r`` (thesis: -0.1), APPLY otherwise.
  Through the valves, RELEASE and APPLY are the two pressure rates ``-K`` and ``+K`` of eq. 2.17.
* **ideal peak-slip oracle**: holds the slip at the tyre's force peak ``s*`` (from the Magic
  Formula coefficients, :meth:`ebike_abs_controller.tyre.TyreCoefficients.peak`) with a band
  ``b`` around it: RELEASE while ``slip < s* - b`` (past the peak, toward lock-up), APPLY while
  ``slip > s* + b``, HOLD in between. It drives the same valves (switching-rate limit, delays) as
  the CBM, so its braking distance is the physical limit of this hardware.

Slip is negative when braking (eq. 2.9). A non-finite slip gives APPLY (plain rider braking), the
fail-safe of every controller here. Commands: :mod:`ebike_abs_controller.commands` constants.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.commands import COMMAND_APPLY, COMMAND_HOLD, COMMAND_RELEASE
from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit
from ebike_abs_controller.tyre import TyreCoefficients

# parameter vector indices
LP_REFERENCE_SLIP = 0
LP_PEAK_SLIP = 1
LP_BAND = 2
BASELINE_PARAM_COUNT = 3


@dataclass(frozen=True)
class BaselineParams:
    """Settings of the bang-bang and oracle controllers.

    Attributes
    ----------
    reference_slip : float
        Bang-bang reference slip ``sigma_r`` (negative; thesis: -0.1).
    peak_slip : float
        Oracle target: the slip of the tyre's force peak (negative).
    oracle_band : float
        Oracle HOLD band half-width around ``peak_slip`` (slip units).
    """

    reference_slip: float = bounded(-1.0, 0.0)
    peak_slip: float = bounded(-1.0, 0.0)
    oracle_band: float = bounded(0.0, 0.5)

    def __post_init__(self) -> None:
        check_fields(self, 'baseline')

    @classmethod
    def for_tyre(
        cls, tyre: TyreCoefficients, reference_slip: float, oracle_band: float
    ) -> BaselineParams:
        """Settings whose oracle target is the force peak of ``tyre`` (eq. 2.13).

        ``reference_slip`` and ``oracle_band`` as the attributes (values: ``cbm.params.yaml``).
        """
        peak_slip, _ = tyre.peak()
        return cls(reference_slip=reference_slip, peak_slip=peak_slip, oracle_band=oracle_band)

    def as_array(self) -> np.ndarray:
        """Parameter vector of shape (BASELINE_PARAM_COUNT,) for the kernels."""
        values = np.zeros(BASELINE_PARAM_COUNT)
        values[LP_REFERENCE_SLIP] = self.reference_slip
        values[LP_PEAK_SLIP] = self.peak_slip
        values[LP_BAND] = self.oracle_band
        return values


@njit
def bangbang_command(slip, params):
    """Eq. 2.17 through the valves: RELEASE if ``slip < sigma_r``, else APPLY."""
    if math.isfinite(slip) and slip < params[LP_REFERENCE_SLIP]:
        return COMMAND_RELEASE
    return COMMAND_APPLY


@njit
def oracle_command(slip, params):
    """Hold ``slip`` within ``peak_slip +- oracle_band``: RELEASE below, APPLY above, else HOLD."""
    if not math.isfinite(slip):
        return COMMAND_APPLY
    if slip < params[LP_PEAK_SLIP] - params[LP_BAND]:
        return COMMAND_RELEASE
    if slip > params[LP_PEAK_SLIP] + params[LP_BAND]:
        return COMMAND_APPLY
    return COMMAND_HOLD
