"""CBM gains scheduled continuously on the friction estimate (``surface: auto``).

Each entry of the gain table (``config/cbm_gains.yaml``, thesis table 3.4 format) belongs to a
surface, and each surface has its peak friction, the Magic Formula's ``D`` in
``config/tyres.yaml`` (table 2.2: dry 1.0, wet 0.82, snow 0.3, ice 0.1). The schedule sorts the
entries by that peak friction and interpolates ``k1``, ``k3`` and the R2 delay linearly in the
friction estimate between the two neighbouring entries (clamped to the first and last entry outside
them). With an explicit surface the schedule is off and the surface's entry is used as it is. The
slip of each tyre's force peak is scheduled the same way (:func:`scheduled_peak_slip`, for the slip
safety net). :func:`nearest_entry` names the entry the schedule is nearest to
(``AbsStatus.surface``).

Parameters: a record of :data:`SCHEDULE_PARAMS_DTYPE` (:func:`schedule_record`).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.gain_table import SurfaceGains
from ebike_abs_controller.jit import njit
from ebike_abs_controller.tyre import TyreCoefficients

MAX_ENTRIES = 8

SCHEDULE_PARAMS_DTYPE = np.dtype(
    [
        ('auto', np.bool_),  # schedule on the friction estimate (False: fixed surface)
        ('count', np.int64),
        ('peak_mu', np.float64, (MAX_ENTRIES,)),  # ascending
        ('k1_mps2', np.float64, (MAX_ENTRIES,)),
        ('k3_mps2', np.float64, (MAX_ENTRIES,)),
        ('release_delay_s', np.float64, (MAX_ENTRIES,)),
        ('peak_slip', np.float64, (MAX_ENTRIES,)),  # the tyre's slip at its force peak (< 0)
        ('fixed_peak_slip', np.float64),  # a fixed surface's peak slip (auto False)
    ]
)


def schedule_entries(
    table: Mapping[str, SurfaceGains], tyres: Mapping[str, TyreCoefficients]
) -> list[tuple[str, float, SurfaceGains]]:
    """(surface, peak friction, gains) of every table entry with a tyre, by ascending friction.

    Raises :class:`ConfigError` when no entry has a tyre, when two share one peak friction, or
    when there are more than :data:`MAX_ENTRIES`.
    """
    entries = sorted(
        ((name, float(tyres[name].D), gains) for name, gains in table.items() if name in tyres),
        key=lambda entry: entry[1],
    )
    if not entries:
        raise ConfigError(
            f'gain schedule: no gain-table entry {sorted(table)} names a tyre {sorted(tyres)}'
        )
    if len(entries) > MAX_ENTRIES:
        raise ConfigError(f'gain schedule: at most {MAX_ENTRIES} entries, got {len(entries)}')
    frictions = [mu for _, mu, _ in entries]
    if len(set(frictions)) != len(frictions):
        raise ConfigError(f'gain schedule: two entries share a peak friction: {frictions}')
    return entries


def schedule_record(
    table: Mapping[str, SurfaceGains],
    tyres: Mapping[str, TyreCoefficients],
    auto: bool,
    surface: str = '',
) -> np.ndarray:
    """0-d record of :data:`SCHEDULE_PARAMS_DTYPE` of ``table`` (see :func:`schedule_entries`).

    ``surface``: the fixed surface (``auto`` False), whose tyre gives ``fixed_peak_slip``.
    """
    record = np.zeros((), dtype=SCHEDULE_PARAMS_DTYPE)
    entries = schedule_entries(table, tyres)
    record['auto'] = auto
    if surface in tyres:
        record['fixed_peak_slip'] = tyres[surface].peak()[0]
    record['count'] = len(entries)
    for k, (name, mu, gains) in enumerate(entries):
        record['peak_mu'][k] = mu
        record['k1_mps2'][k] = gains.k1_mps2
        record['k3_mps2'][k] = gains.k3_mps2
        record['release_delay_s'][k] = gains.release_delay_s
        record['peak_slip'][k] = tyres[name].peak()[0]
    return record


@njit
def _interpolate(values, peak_mu, count, mu):
    if mu <= peak_mu[0] or count == 1:
        return values[0]
    for k in range(1, count):
        if mu <= peak_mu[k]:
            weight = (mu - peak_mu[k - 1]) / (peak_mu[k] - peak_mu[k - 1])
            return values[k - 1] + weight * (values[k] - values[k - 1])
    return values[count - 1]


@njit
def scheduled_gains(schedule, mu):
    """(k1_mps2, k3_mps2, release_delay_s) at friction estimate ``mu``."""
    count = schedule.count
    return (
        _interpolate(schedule.k1_mps2, schedule.peak_mu, count, mu),
        _interpolate(schedule.k3_mps2, schedule.peak_mu, count, mu),
        _interpolate(schedule.release_delay_s, schedule.peak_mu, count, mu),
    )


@njit
def scheduled_peak_slip(schedule, mu):
    """Slip of the tyre's force peak at friction ``mu`` (the fixed surface's without auto)."""
    if not schedule.auto:
        return schedule.fixed_peak_slip
    return _interpolate(schedule.peak_slip, schedule.peak_mu, schedule.count, mu)


def nearest_entry(entries: list[tuple[str, float, SurfaceGains]], mu: float) -> str:
    """Name of the entry whose peak friction is nearest to ``mu`` ('' for NaN)."""
    if not np.isfinite(mu):
        return ''
    return min(entries, key=lambda entry: abs(entry[1] - mu))[0]
