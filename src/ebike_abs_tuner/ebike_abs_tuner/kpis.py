"""Key performance indicators of one braking run, from its time series.

All inputs are arrays of shape (T,) sampled at the same instants ``t_s`` (strictly increasing).
Sign convention of the plant (``PlantState.msg``): x forward, braking force ``fx_n`` negative, slip
negative while braking, -1 = locked wheel. Valve command codes are those of ``ValveCommand.msg``:
0 APPLY, 1 HOLD, 2 RELEASE.

The KPIs follow the thesis (section 3.3: braking distance obtained by integrating the bike speed,
table 3.3: distance covered within 0.85 s) and the regulations on braking performance
(UN ECE R78 annex 3 for motorcycles, UN ECE R13 annex 4 for vehicles: mean fully developed
deceleration, MFDD).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

APPLY = 0
HOLD = 1
RELEASE = 2
VALVE_COMMAND_CODES = (APPLY, HOLD, RELEASE)

KMH_PER_MPS = 3.6
MFDD_START_FRACTION = 0.8  # v_b = 0.8 v_0 (R78 annex 3, R13 annex 4)
MFDD_END_FRACTION = 0.1  # v_e = 0.1 v_0
LOCK_SLIP = -0.9  # slip below which the wheel counts as locked (RunEpisode.action)
LOCK_MIN_DURATION_S = 0.05  # locked for longer than this -> lock-up
DEEP_SLIP = -0.5  # slip below which the tyre is far past its friction peak
DEFAULT_STOP_SPEED_MPS = 8.0 / KMH_PER_MPS  # thesis runs end at 8 km/h
DEFAULT_WINDOW_S = 0.85  # thesis table 3.3
DEFAULT_REST_SPEED_MPS = 0.01  # "at rest" below 1 cm/s
STAMP_RESOLUTION_S = 1e-9  # ROS stamps are whole nanoseconds: durations compare to this tolerance

KpiValue = float | int | bool | str | None


@dataclass(frozen=True)
class SpeedCrossing:
    """First instant the speed falls to a threshold, linearly interpolated between samples.

    Attributes
    ----------
    index : int
        First sample at or below the threshold.
    time_s : float
        Interpolated crossing time.
    position_m : float
        Interpolated position at the crossing.
    """

    index: int
    time_s: float
    position_m: float


@dataclass(frozen=True)
class Mfdd:
    """Mean fully developed deceleration (UN ECE R78 annex 3 / R13 annex 4).

    Attributes
    ----------
    mfdd_mps2 : float or None
        MFDD = (v_b^2 - v_e^2) / (25.92 (s_e - s_b)) with v in km/h and s in m; ``None`` when the
        run never gets below v_b.
    start_speed_kmh : float
        v_b = 0.8 v_0.
    end_speed_kmh : float
        v_e = 0.1 v_0, or the lowest speed reached when the run ends above 0.1 v_0.
    end_speed_is_lowest_reached : bool
        True when v_e had to be replaced by the lowest speed reached (the run ended first).
    """

    mfdd_mps2: float | None
    start_speed_kmh: float
    end_speed_kmh: float
    end_speed_is_lowest_reached: bool


def speed_crossing(
    t_s: np.ndarray, speed_mps: np.ndarray, position_m: np.ndarray, threshold_mps: float
) -> SpeedCrossing | None:
    """Find the first time the speed is at or below ``threshold_mps``.

    Parameters
    ----------
    t_s, speed_mps, position_m : np.ndarray
        Shape (T,): sample times, bike speed, distance travelled.
    threshold_mps : float
        Speed to reach.

    Returns
    -------
    SpeedCrossing or None
        Crossing interpolated linearly between the last sample above and the first at or below
        the threshold; ``None`` if the speed never gets there.
    """
    below = np.flatnonzero(speed_mps <= threshold_mps)
    if below.size == 0:
        return None
    k = int(below[0])
    if k == 0:
        return SpeedCrossing(0, float(t_s[0]), float(position_m[0]))
    fraction = (speed_mps[k - 1] - threshold_mps) / (speed_mps[k - 1] - speed_mps[k])
    return SpeedCrossing(
        index=k,
        time_s=float(t_s[k - 1] + fraction * (t_s[k] - t_s[k - 1])),
        position_m=float(position_m[k - 1] + fraction * (position_m[k] - position_m[k - 1])),
    )


def window_distance(t_s: np.ndarray, position_m: np.ndarray, window_s: float) -> tuple[float, bool]:
    """Distance covered within ``window_s`` of the start (thesis table 3.3 uses 0.85 s).

    Parameters
    ----------
    t_s, position_m : np.ndarray
        Shape (T,): sample times and distance travelled.
    window_s : float
        Window length from the first sample.

    Returns
    -------
    tuple[float, bool]
        Distance in m (position interpolated at t_0 + window_s) and whether the trace covers the
        whole window; if it does not, the distance is the one covered up to the last sample.
    """
    end_s = t_s[0] + window_s
    complete = bool(t_s[-1] >= end_s)
    position_end = np.interp(min(end_s, t_s[-1]), t_s, position_m)
    return float(position_end - position_m[0]), complete


def mean_fully_developed_deceleration(
    t_s: np.ndarray, speed_mps: np.ndarray, position_m: np.ndarray
) -> Mfdd:
    """MFDD per UN ECE R78 annex 3 / R13 annex 4.

    MFDD = (v_b^2 - v_e^2) / (25.92 (s_e - s_b)), v in km/h, s in m, with v_b = 0.8 v_0 and
    v_e = 0.1 v_0 (v_0: speed when braking starts, the first sample). Runs that end before
    0.1 v_0 (the thesis stops at 8 km/h) use v_e = the lowest speed reached, and say so.

    Parameters
    ----------
    t_s, speed_mps, position_m : np.ndarray
        Shape (T,): sample times, bike speed, distance travelled.

    Returns
    -------
    Mfdd
        The deceleration and the speeds it was measured between.
    """
    v0_mps = float(speed_mps[0])
    vb_mps = MFDD_START_FRACTION * v0_mps
    ve_mps = MFDD_END_FRACTION * v0_mps
    end = speed_crossing(t_s, speed_mps, position_m, ve_mps)
    lowest_reached = end is None
    if end is None:
        k_min = int(np.argmin(speed_mps))
        ve_mps = float(speed_mps[k_min])
        end = SpeedCrossing(k_min, float(t_s[k_min]), float(position_m[k_min]))
    start = speed_crossing(t_s, speed_mps, position_m, vb_mps)
    vb_kmh, ve_kmh = vb_mps * KMH_PER_MPS, ve_mps * KMH_PER_MPS
    value = None
    if start is not None and ve_mps < vb_mps and end.position_m > start.position_m:
        value = (vb_kmh**2 - ve_kmh**2) / (25.92 * (end.position_m - start.position_m))
    return Mfdd(value, vb_kmh, ve_kmh, lowest_reached)


def release_cycles(valve_command: np.ndarray) -> int:
    """Count entries into RELEASE (a run that starts in RELEASE counts one entry).

    Parameters
    ----------
    valve_command : np.ndarray
        Shape (T,): valve command codes (0 APPLY, 1 HOLD, 2 RELEASE).

    Returns
    -------
    int
        Number of samples that are RELEASE while the previous one is not.
    """
    releasing = valve_command == RELEASE
    return int(releasing[0]) + int(np.count_nonzero(releasing[1:] & ~releasing[:-1]))


def longest_lock_s(t_s: np.ndarray, slip: np.ndarray, lock_slip: float = LOCK_SLIP) -> float:
    """Longest time the slip stays below ``lock_slip``.

    A run of samples below the threshold lasts from its first sample to the first sample after
    it (or to the last sample of the trace).

    Parameters
    ----------
    t_s, slip : np.ndarray
        Shape (T,): sample times and longitudinal slip.
    lock_slip : float
        Threshold (RunEpisode.action: -0.9).

    Returns
    -------
    float
        Duration in s, 0.0 if the slip never goes below the threshold.
    """
    locked = np.concatenate(([False], slip < lock_slip, [False]))
    edges = np.flatnonzero(np.diff(locked.astype(np.int8)))
    starts, stops = edges[0::2], edges[1::2]
    if starts.size == 0:
        return 0.0
    stop_times = t_s[np.minimum(stops, t_s.size - 1)]
    return float(np.max(stop_times - t_s[starts]))


def compute_kpis(
    t_s: np.ndarray,
    speed_mps: np.ndarray,
    position_m: np.ndarray,
    slip: np.ndarray,
    caliper_pressure_bar: np.ndarray,
    fx_n: np.ndarray,
    fz_n: np.ndarray,
    valve_command: np.ndarray,
    *,
    stop_speed_mps: float = DEFAULT_STOP_SPEED_MPS,
    window_s: float = DEFAULT_WINDOW_S,
    rest_speed_mps: float = DEFAULT_REST_SPEED_MPS,
    oracle_adhesion_utilisation: float | None = None,
) -> dict[str, KpiValue]:
    """Compute every KPI of one braking run.

    Distances and times are measured from the first sample (the lever is pulled there). The
    braking phase runs from the first sample with caliper pressure > 0 to the stop-speed
    crossing (or the end of the trace). Means and fractions over the braking phase are taken over
    its samples (time fractions for the plant's uniform sampling).

    Parameters
    ----------
    t_s : np.ndarray
        Shape (T,): sample times, strictly increasing, T >= 2.
    speed_mps : np.ndarray
        Shape (T,): bike speed v_x.
    position_m : np.ndarray
        Shape (T,): distance travelled x.
    slip : np.ndarray
        Shape (T,): longitudinal slip (the relaxed slip kappa of eq. 2.10), -1 = locked.
    caliper_pressure_bar : np.ndarray
        Shape (T,): caliper pressure.
    fx_n : np.ndarray
        Shape (T,): longitudinal tyre force F_x (negative when braking).
    fz_n : np.ndarray
        Shape (T,): normal force F_z (>= 0).
    valve_command : np.ndarray
        Shape (T,): valve command codes (0 APPLY, 1 HOLD, 2 RELEASE) in force at each sample.
    stop_speed_mps : float
        Speed that ends the braking distance (thesis: 8 km/h).
    window_s : float
        Window of the "distance within T" KPI (thesis table 3.3: 0.85 s).
    rest_speed_mps : float
        Speed below which the bike counts as at rest.
    oracle_adhesion_utilisation : float, optional
        Adhesion utilisation of a reference (ideal slip) run; gives the ratio KPI.

    Returns
    -------
    dict[str, float | int | bool | str | None]
        JSON-ready KPIs, units in the keys; ``None`` where a KPI does not apply.

    Raises
    ------
    ValueError
        If an input has the wrong shape, a non-finite value, non-increasing times, an unknown
        valve code, or a setting is out of range; the message names the bad input.
    """
    t_s = _series('t_s', t_s)
    length = t_s.size
    if length < 2:
        raise ValueError(f't_s must hold at least 2 samples, got {length}')
    steps = np.diff(t_s)
    if np.any(steps <= 0.0):
        k = int(np.flatnonzero(steps <= 0.0)[0]) + 1
        raise ValueError(f't_s must increase strictly: t_s[{k}]={float(t_s[k])!r} <= t_s[{k - 1}]')
    speed_mps = _series('speed_mps', speed_mps, length)
    position_m = _series('position_m', position_m, length)
    slip = _series('slip', slip, length)
    caliper_pressure_bar = _series('caliper_pressure_bar', caliper_pressure_bar, length)
    fx_n = _series('fx_n', fx_n, length)
    fz_n = _series('fz_n', fz_n, length)
    valve_command = _series('valve_command', valve_command, length)
    unknown = ~np.isin(valve_command, VALVE_COMMAND_CODES)
    if np.any(unknown):
        k = int(np.flatnonzero(unknown)[0])
        raise ValueError(
            f'valve_command[{k}]={float(valve_command[k])!r} is not a ValveCommand code '
            f'{VALVE_COMMAND_CODES}'
        )
    for name, value in (
        ('stop_speed_mps', stop_speed_mps),
        ('window_s', window_s),
        ('rest_speed_mps', rest_speed_mps),
    ):
        if not np.isfinite(value) or value < 0.0:
            raise ValueError(f'{name}={value!r} must be a finite value >= 0')

    t0_s = float(t_s[0])
    v0_mps = float(speed_mps[0])
    stop = speed_crossing(t_s, speed_mps, position_m, stop_speed_mps)
    rest = speed_crossing(t_s, speed_mps, position_m, rest_speed_mps)
    window_m, window_complete = window_distance(t_s, position_m, window_s)
    mfdd = mean_fully_developed_deceleration(t_s, speed_mps, position_m)

    end_s = stop.time_s if stop is not None else float(t_s[-1])
    pressurised = np.flatnonzero(caliper_pressure_bar > 0.0)
    onset_s = float(t_s[pressurised[0]]) if pressurised.size else None
    braking = (t_s >= onset_s) & (t_s <= end_s) if onset_s is not None else np.zeros(length, bool)
    loaded = braking & (fz_n > 0.0)
    adhesion = float(np.mean(np.abs(fx_n[loaded]) / fz_n[loaded])) if loaded.any() else None
    adhesion_ratio = None
    if adhesion is not None and oracle_adhesion_utilisation:
        adhesion_ratio = adhesion / oracle_adhesion_utilisation

    cycles = release_cycles(valve_command)
    releasing = np.flatnonzero(valve_command == RELEASE)
    abs_active_s = max(0.0, end_s - float(t_s[releasing[0]])) if releasing.size else 0.0
    if cycles == 0:
        modulation_hz: float | None = 0.0
    elif abs_active_s > 0.0:
        modulation_hz = cycles / abs_active_s
    else:
        modulation_hz = None
    if stop is not None:
        decel_mps2 = (v0_mps - stop_speed_mps) / (stop.time_s - t0_s) if stop.index else None
    else:
        decel_mps2 = (v0_mps - float(speed_mps[-1])) / (float(t_s[-1]) - t0_s)
    lock_s = longest_lock_s(t_s, slip)
    braking_slip = slip[braking]

    return {
        'duration_s': float(t_s[-1]) - t0_s,
        'distance_m': float(position_m[-1] - position_m[0]),
        'initial_speed_mps': v0_mps,
        'final_speed_mps': float(speed_mps[-1]),
        'stop_speed_mps': float(stop_speed_mps),
        'stopped': stop is not None,
        'braking_distance_m': stop.position_m - float(position_m[0]) if stop else None,
        'stop_time_s': stop.time_s - t0_s if stop else None,
        'at_rest': rest is not None,
        'distance_to_rest_m': rest.position_m - float(position_m[0]) if rest else None,
        'time_to_rest_s': rest.time_s - t0_s if rest else None,
        'window_s': float(window_s),
        'window_distance_m': window_m,
        'window_complete': window_complete,
        'mfdd_mps2': mfdd.mfdd_mps2,
        'mfdd_start_speed_kmh': mfdd.start_speed_kmh,
        'mfdd_end_speed_kmh': mfdd.end_speed_kmh,
        'mfdd_end_speed_is_lowest_reached': mfdd.end_speed_is_lowest_reached,
        'mfdd_note': (
            'v_e = lowest speed reached (run ended above 0.1 v_0)'
            if mfdd.end_speed_is_lowest_reached
            else 'v_e = 0.1 v_0'
        ),
        'mean_decel_mps2': decel_mps2,
        'brake_onset_s': onset_s - t0_s if onset_s is not None else None,
        'max_caliper_pressure_bar': float(np.max(caliper_pressure_bar)),
        'peak_fx_n': float(np.max(np.abs(fx_n))),
        'adhesion_utilisation': adhesion,
        'adhesion_utilisation_ratio_to_oracle': adhesion_ratio,
        'min_slip': float(braking_slip.min()) if braking_slip.size else None,
        'mean_slip': float(braking_slip.mean()) if braking_slip.size else None,
        'deep_slip_fraction': (
            float(np.mean(braking_slip < DEEP_SLIP)) if braking_slip.size else None
        ),
        'release_cycles': cycles,
        'abs_active_s': abs_active_s,
        'pressure_modulation_hz': modulation_hz,
        'longest_lock_s': lock_s,
        'locked': lock_s > LOCK_MIN_DURATION_S + STAMP_RESOLUTION_S,
    }


def _series(name: str, values: np.ndarray, length: int | None = None) -> np.ndarray:
    """Check one input series: 1-D, finite, of ``length`` samples; return it as float, (T,)."""
    array = np.asarray(values, dtype=float)
    if array.ndim != 1:
        raise ValueError(f'{name} must have shape (T,), got shape {array.shape}')
    if length is not None and array.size != length:
        raise ValueError(f'{name} has {array.size} samples, t_s has {length}')
    bad = np.flatnonzero(~np.isfinite(array))
    if bad.size:
        k = int(bad[0])
        raise ValueError(f'{name}[{k}]={float(array[k])!r} is not finite')
    return array


def pitch_kpis(
    t_s: np.ndarray, pitch_angle_rad: np.ndarray, rear_lift_m: np.ndarray, pitched_over: np.ndarray
) -> dict[str, float | bool]:
    """Pitch KPIs of a run of the two-wheel model (all 0 / False in the single-wheel model).

    Parameters
    ----------
    t_s, pitch_angle_rad, rear_lift_m, pitched_over : np.ndarray
        Shape (T,): the plant's stamps, pitch angle (nose down > 0), height of the rear contact
        above the road and pitch-over flag (PlantState).

    Returns
    -------
    dict
        ``pitch_over``, ``max_pitch_deg``, ``max_rear_lift_m`` and ``rear_lift_time_s`` (the
        periods that end with the rear wheel in the air), as the batch runner reports them.
    """
    pitch = np.asarray(pitch_angle_rad, dtype=float)
    period_s = float(np.median(np.diff(t_s))) if pitch.size > 1 else 0.0
    return {
        'pitch_over': bool(np.any(np.asarray(pitched_over, dtype=float) > 0.5)),
        'max_pitch_deg': float(np.degrees(pitch.max(initial=0.0))),
        'max_rear_lift_m': float(np.asarray(rear_lift_m, dtype=float).max(initial=0.0)),
        'rear_lift_time_s': float(np.count_nonzero(pitch[1:] > 0.0) * period_s),
    }
