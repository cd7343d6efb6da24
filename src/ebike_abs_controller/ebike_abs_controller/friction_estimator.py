"""Online estimate of the road's peak friction coefficient from the bike deceleration.

With the front brake alone the tyre's longitudinal force is the bike's braking force, ``F_x =
m a``, and its normal load is the static front load plus the load transfer (eqs. 2.7-2.8),
``F_z = m g lambda + m a h_G / L``. The friction the road delivers at deceleration ``a`` is so

    mu(a) = a / (g lambda + a h_G / L)                       (table 2.3: lambda, h_G, L)

and the bike needs no mass. It is a **lower bound** of the peak friction at every instant, and
close to it when the front wheel starts to run away (the tyre has just passed its force peak).
The estimate ``mu_hat``, re-estimated at every sample:

* never stays below what the road is delivering now: ``mu_hat >= mu(a)`` (a low -> high jump
  raises it as soon as the bike decelerates harder than the estimate allows);
* at every run-away (a release starting: P boundary or slip safety net) the tyre has just passed
  its force peak. The measured deceleration lags the tyre force (the rear wheel's estimator
  window and the low-pass, about ``evaluation_delay_s``), so ``evaluation_delay_s`` after the
  run-away ``mu_hat`` becomes ``runaway_margin mu(a)``: the peak just passed, measured at its own
  instant. A high -> low jump is therefore caught at the first release on the new surface (that
  release's deceleration is the new surface's, not the old one's still in the filters);
* while the slip controller holds the pressure at the tyre's peak slip (``at_peak``), the tyre
  delivers its peak: ``mu_hat = mu(a)``, without the run-away margin (the slip hold acts at 0.7
  of the peak slip, where the Magic Formula of every surface of table 2.2 gives more than 99 %
  of its peak force; the margin there put the wet estimate 5 % above the wet tyre's peak, a
  quarter of the way to the dry entry's gains);
* after ``probe_delay_s`` without either, and only while ``may_probe``, it rises at
  ``probe_rate_per_s``: the schedule probes upward, so that after a low -> high jump it does not
  keep ice pressure on a wet road while the bike decelerates only as hard as the low estimate
  lets it. With the rear reference the controller probes only while it holds the pressure
  (HOLD, the pressure kept below the rider's): while the pressure rises (APPLY) the delivered
  friction rises with it and ``mu_hat >= mu(a)`` follows without probing, and probing then only
  ran ahead of the tyre (before the first run-away of a wet stop it carried the estimate to the
  dry entry, whose gains let the wheel lock). Front-only (no slip to hold on, no release gate)
  it probes whenever there was no run-away: that is what brings a dry stop to the dry entry;
* it stays within ``[mu_min, mu_max]``.

State: one record of :data:`FRICTION_STATE_DTYPE` per episode; parameters: a record of
:data:`FRICTION_PARAMS_DTYPE` (:meth:`FrictionParams.record`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields
from ebike_abs_controller.jit import njit

FRICTION_STATE_DTYPE = np.dtype(
    [
        ('started', np.bool_),
        ('mu_hat', np.float64),  # the estimate
        ('mu_now', np.float64),  # mu(a) at the last sample
        ('evaluation_pending', np.bool_),  # a run-away waits for its evaluation
        ('evaluation_time_s', np.float64),  # when
        ('last_runaway_s', np.float64),  # last run-away or peak evidence (probing waits for it)
        ('time_s', np.float64),
    ]
)

FRICTION_PARAMS_DTYPE = np.dtype(
    [
        ('gravity_mps2', np.float64),
        ('front_weight_fraction', np.float64),
        ('cog_height_m', np.float64),
        ('wheelbase_m', np.float64),
        ('initial_mu', np.float64),
        ('mu_min', np.float64),
        ('mu_max', np.float64),
        ('runaway_margin', np.float64),
        ('evaluation_delay_s', np.float64),
        ('probe_delay_s', np.float64),
        ('probe_rate_per_s', np.float64),
    ]
)


@dataclass(frozen=True)
class FrictionParams:
    """Settings of the friction estimate (module docstring); geometry from table 2.3."""

    gravity_mps2: float = bounded(0.0, 100.0, strict_min=True)
    front_weight_fraction: float = bounded(0.0, 1.0, strict_min=True)
    cog_height_m: float = bounded(0.0, 10.0)
    wheelbase_m: float = bounded(0.0, 10.0, strict_min=True)
    initial_mu: float = bounded(0.0, 2.0, strict_min=True)
    mu_min: float = bounded(0.0, 2.0, strict_min=True)
    mu_max: float = bounded(0.0, 2.0, strict_min=True)
    runaway_margin: float = bounded(0.5, 2.0)
    evaluation_delay_s: float = bounded(0.0, 1.0)
    probe_delay_s: float = bounded(0.0, 10.0)
    probe_rate_per_s: float = bounded(0.0, 100.0)

    def __post_init__(self) -> None:
        check_fields(self, 'friction estimate')

    def record(self) -> np.ndarray:
        """0-d record of :data:`FRICTION_PARAMS_DTYPE`."""
        values = np.zeros((), dtype=FRICTION_PARAMS_DTYPE)
        for name in FRICTION_PARAMS_DTYPE.names:
            values[name] = getattr(self, name)
        return values


@njit
def friction_at(decel_mps2, params):
    """``mu(a) = a / (g lambda + a h_G / L)``, 0 for ``a <= 0``."""
    if decel_mps2 <= 0.0:
        return 0.0
    load = params.gravity_mps2 * params.front_weight_fraction
    load += decel_mps2 * params.cog_height_m / params.wheelbase_m
    return decel_mps2 / load


@njit
def update_friction(fr, time_s, decel_mps2, runaway, at_peak, may_probe, params):
    """Update the estimate at one sample; returns ``mu_hat``.

    Parameters
    ----------
    fr : record of FRICTION_STATE_DTYPE
        Updated in place.
    time_s : float
        Sample stamp.
    decel_mps2 : float
        Bike deceleration estimate (positive when braking).
    runaway : bool
        A release started at this sample (the front wheel runs away).
    at_peak : bool
        The pressure is held at the tyre's peak slip (the tyre delivers its peak friction).
    may_probe : bool
        The estimate may probe upward at this sample (module docstring).
    params : record of FRICTION_PARAMS_DTYPE
    """
    if not fr.started:
        fr.started = True
        fr.mu_hat = params.initial_mu
        fr.evaluation_pending = False
        fr.last_runaway_s = time_s
        fr.time_s = time_s
    elapsed_s = max(time_s - fr.time_s, 0.0)
    fr.time_s = time_s
    mu_now = friction_at(decel_mps2, params)
    fr.mu_now = mu_now
    if runaway:
        fr.evaluation_pending = True
        fr.evaluation_time_s = time_s + params.evaluation_delay_s
        fr.last_runaway_s = time_s
    mu = fr.mu_hat
    if fr.evaluation_pending:
        if time_s + 1e-9 >= fr.evaluation_time_s:
            fr.evaluation_pending = False
            mu = params.runaway_margin * mu_now
            fr.last_runaway_s = time_s
    elif at_peak:
        mu = mu_now
        fr.last_runaway_s = time_s
    elif may_probe and time_s - fr.last_runaway_s >= params.probe_delay_s:
        mu += params.probe_rate_per_s * elapsed_s
    mu = max(mu, mu_now)
    fr.mu_hat = min(max(mu, params.mu_min), params.mu_max)
    return fr.mu_hat
