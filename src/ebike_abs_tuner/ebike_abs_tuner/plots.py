"""Figures of braking runs in the layout of the thesis's figures 3.4-3.11 (matplotlib, Agg).

Figures are built with :class:`matplotlib.figure.Figure` directly (no pyplot, no global state)
and written as PNG.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from ebike_abs_tuner.bag_io import RunTrace
from ebike_abs_tuner.kpis import APPLY, HOLD, RELEASE
from ebike_abs_tuner.open_loop_replay import ReplayTrace

DPI = 120


def wheel_deceleration_mps2(trace: RunTrace, wheel_radius_m: float) -> np.ndarray:
    """Wheel deceleration -omega_dot R of the plant's wheel speed (CBM's P1 quantity, table 3.1).

    Parameters
    ----------
    trace : RunTrace
        The run.
    wheel_radius_m : float
        R_wheel.

    Returns
    -------
    np.ndarray
        Shape (T,): -d(omega)/dt * R by central differences, positive when the wheel slows down.
    """
    return -np.gradient(trace.wheel_speed_radps, trace.t_s) * wheel_radius_m


def plot_run(
    trace: RunTrace,
    path: str | Path,
    *,
    wheel_radius_m: float,
    k1_mps2: float | None = None,
    k3_mps2: float | None = None,
) -> Path:
    """Write the six-panel figure of one run (thesis figures 3.4-3.11), eight with the pitch.

    The two-wheel model adds pitch angle and rear normal load (when the bag holds them).

    Panels: bike speed and wheel speed x R; slip; caliper and lever pressure; valve command;
    F_x; wheel deceleration -omega_dot R with the CBM boundaries P1 (-omega_dot R > k1: release)
    and R3 (omega_dot R > k3: re-apply, i.e. -omega_dot R < -k3).

    Parameters
    ----------
    trace : RunTrace
        The run.
    path : str or Path
        PNG file to write (parent directories are created).
    wheel_radius_m : float
        R_wheel, for omega R and the wheel deceleration.
    k1_mps2, k3_mps2 : float, optional
        CBM thresholds to draw; None: no line.

    Returns
    -------
    Path
        The file written.
    """
    pitch = trace.pitch_angle_rad is not None and trace.rear_normal_force_n is not None
    figure = Figure(figsize=(12, 12 if pitch else 9), layout='constrained')
    axes = figure.subplots(4 if pitch else 3, 2, sharex=True).ravel()
    t = trace.t_s
    axes[0].plot(t, trace.speed_mps, label='bike speed $v_x$')
    axes[0].plot(t, trace.wheel_speed_radps * wheel_radius_m, label=r'wheel speed $\omega R$')
    axes[0].set_ylabel('speed [m/s]')
    axes[0].legend()
    axes[1].plot(t, trace.relaxed_slip, label=r'relaxed slip $\kappa$')
    axes[1].axhline(-1.0, color='grey', linestyle=':', linewidth=0.8)
    axes[1].set_ylabel('slip [-]')
    axes[1].legend()
    axes[2].plot(t, trace.caliper_pressure_bar, label='caliper')
    axes[2].plot(t, trace.lever_pressure_bar, linestyle='--', label='lever (master)')
    axes[2].set_ylabel('pressure [bar]')
    axes[2].legend()
    axes[3].step(t, trace.valve_command, where='post')
    axes[3].set_yticks([APPLY, HOLD, RELEASE], ['APPLY', 'HOLD', 'RELEASE'])
    axes[3].set_ylabel('valve command')
    axes[4].plot(t, trace.fx_n)
    axes[4].set_ylabel('$F_x$ [N]')
    axes[5].plot(t, wheel_deceleration_mps2(trace, wheel_radius_m), label=r'plant $-\dot\omega R$')
    if trace.status_t_s is not None and trace.wheel_deceleration_mps2 is not None:
        axes[5].plot(
            trace.status_t_s, trace.wheel_deceleration_mps2, '.', markersize=3, label='CBM estimate'
        )
    if k1_mps2 is not None:
        axes[5].axhline(k1_mps2, color='red', linestyle='--', label=f'P1: $k_1$ = {k1_mps2:g}')
    if k3_mps2 is not None:
        axes[5].axhline(-k3_mps2, color='green', linestyle='--', label=f'R3: $-k_3$ = {-k3_mps2:g}')
    axes[5].set_ylabel(r'$-\dot\omega R$ [m/s$^2$]')
    axes[5].legend()
    if pitch:  # two-wheel model: does the rear stay on the ground?
        axes[6].plot(t, np.degrees(trace.pitch_angle_rad))
        axes[6].set_ylabel('pitch (nose down) [deg]')
        axes[7].plot(t, trace.rear_normal_force_n)
        axes[7].set_ylabel('rear normal load [N]')
    for axis in axes:
        axis.grid(True, alpha=0.3)
    for axis in axes[-2:]:
        axis.set_xlabel('time [s]')
    figure.suptitle(trace.label)
    return _save(figure, path)


def plot_comparison(traces: Sequence[RunTrace], path: str | Path, *, wheel_radius_m: float) -> Path:
    """Write a side-by-side figure of several runs (e.g. ABS on vs off), one column per run.

    Rows: speeds (v_x and omega R), slip, caliper pressure, F_x; each row shares its y axis so the
    runs compare at a glance.

    Parameters
    ----------
    traces : Sequence[RunTrace]
        The runs, at least one.
    path : str or Path
        PNG file to write.
    wheel_radius_m : float
        R_wheel, for omega R.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ValueError
        If ``traces`` is empty.
    """
    if not traces:
        raise ValueError('plot_comparison needs at least one run, got none')
    columns = len(traces)
    figure = Figure(figsize=(4 * columns + 1, 9), layout='constrained')
    grid = figure.subplots(4, columns, sharex=True, sharey='row', squeeze=False)
    for column, trace in enumerate(traces):
        speed, slip, pressure, force = grid[:, column]
        speed.set_title(trace.label)
        speed.plot(trace.t_s, trace.speed_mps, label='$v_x$')
        speed.plot(trace.t_s, trace.wheel_speed_radps * wheel_radius_m, label=r'$\omega R$')
        slip.plot(trace.t_s, trace.relaxed_slip)
        pressure.plot(trace.t_s, trace.caliper_pressure_bar)
        force.plot(trace.t_s, trace.fx_n)
        force.set_xlabel('time [s]')
        for axis in grid[:, column]:
            axis.grid(True, alpha=0.3)
    grid[0, 0].legend()
    for axis, label in zip(
        grid[:, 0],
        ('speed [m/s]', r'slip $\kappa$ [-]', 'caliper [bar]', '$F_x$ [N]'),
        strict=True,
    ):
        axis.set_ylabel(label)
    return _save(figure, path)


def plot_overlay(traces: Sequence[RunTrace], onsets_s: Sequence[float], path: str | Path) -> Path:
    """Write speed, slip and caliper pressure of any number of runs on shared axes.

    Each run's time is measured from its own brake onset (``onsets_s``), so runs braked at
    different moments line up. A signal a run does not hold (NaN) is left out of its panel.

    Parameters
    ----------
    traces : Sequence[RunTrace]
        The runs, at least one.
    onsets_s : Sequence[float]
        Brake onset of each run, s since its first sample.
    path : str or Path
        PNG file to write.

    Returns
    -------
    Path
        The file written.

    Raises
    ------
    ValueError
        If ``traces`` is empty or ``onsets_s`` does not match it.
    """
    if not traces or len(onsets_s) != len(traces):
        raise ValueError(
            f'plot_overlay needs one onset per run, got {len(onsets_s)} for {len(traces)}'
        )
    figure = Figure(figsize=(11, 9), layout='constrained')
    speed, slip, pressure = figure.subplots(3, 1, sharex=True)
    for trace, onset_s in zip(traces, onsets_s, strict=True):
        t = trace.t_s - onset_s
        (line,) = speed.plot(t, trace.speed_mps, label=trace.label)
        if np.isfinite(trace.relaxed_slip).any():
            slip.plot(t, trace.relaxed_slip, color=line.get_color())
        if np.isfinite(trace.caliper_pressure_bar).any():
            pressure.plot(t, trace.caliper_pressure_bar, color=line.get_color())
    speed.set_ylabel('bike speed [m/s]')
    speed.legend()
    slip.axhline(-1.0, color='grey', linestyle=':', linewidth=0.8)
    slip.set_ylabel(r'slip $\kappa$ [-]')
    pressure.set_ylabel('caliper pressure [bar]')
    pressure.set_xlabel('time since brake onset [s]')
    for axis in (speed, slip, pressure):
        axis.grid(True, alpha=0.3)
        axis.axvline(0.0, color='grey', linewidth=0.8)
    figure.suptitle(f'{len(traces)} runs aligned at brake onset')
    return _save(figure, path)


def plot_replay(
    traces: Sequence[ReplayTrace],
    labels: Sequence[str],
    path: str | Path,
    *,
    wheel_radius_m: float,
    title: str = '',
) -> Path:
    """Write the figure of open-loop replays of one ride against its recorded commands.

    Panels: measured wheel speeds omega R (front; rear when recorded); the controller's
    estimated wheel deceleration -omega_dot R per replay; valve commands, recorded (when the bag
    holds them) and replayed (one line per replay, slightly offset so that equal ones show).

    Parameters
    ----------
    traces : Sequence[ReplayTrace]
        Replays of the same ride (:func:`ebike_abs_tuner.open_loop_replay.replay_ride`).
    labels : Sequence[str]
        Their names.
    path : str or Path
        PNG file to write.
    wheel_radius_m : float
        R, for omega R.
    title : str
        Figure title (the bag).

    Returns
    -------
    Path
        The file written.
    """
    figure = Figure(figsize=(12, 8), layout='constrained')
    speed, deceleration, command = figure.subplots(3, 1, sharex=True)
    first = traces[0]
    speed.plot(first.t_s, first.front_speed_radps * wheel_radius_m, label=r'front $\omega R$')
    if np.isfinite(first.rear_speed_radps).any():
        speed.plot(first.t_s, first.rear_speed_radps * wheel_radius_m, label=r'rear $\omega R$')
    speed.set_ylabel('wheel speed [m/s]')
    speed.legend()
    if first.recorded_command is not None:
        recorded = first.recorded_command >= 0
        command.step(
            first.t_s[recorded],
            first.recorded_command[recorded],
            where='post',
            color='grey',
            linewidth=3,
            alpha=0.5,
            label='recorded',
        )
    for offset, (trace, label) in enumerate(zip(traces, labels, strict=True)):
        deceleration.plot(trace.t_s, trace.wheel_deceleration_mps2, label=label)
        command.step(
            trace.t_s, trace.command + 0.06 * (offset + 1), where='post', label=f'replay {label}'
        )
    deceleration.set_ylabel(r'estimated $-\dot\omega R$ [m/s$^2$]')
    deceleration.legend()
    command.set_yticks([APPLY, HOLD, RELEASE], ['APPLY', 'HOLD', 'RELEASE'])
    command.set_ylabel('valve command')
    command.set_xlabel('time since the first sample [s]')
    command.legend()
    for axis in (speed, deceleration, command):
        axis.grid(True, alpha=0.3)
    figure.suptitle(f'open-loop replay: {title}' if title else 'open-loop replay')
    return _save(figure, path)


def _save(figure: Figure, path: str | Path) -> Path:
    """Write ``figure`` as PNG; return the path."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(target, dpi=DPI)
    return target
