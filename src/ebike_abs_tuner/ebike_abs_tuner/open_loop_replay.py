"""Open-loop replay: recorded wheel-speed samples through the controller core, sample by sample.

:func:`replay_ride` feeds the front WheelSpeed stream of a :class:`RecordedRide` (and the rear
one, when recorded) to :class:`~ebike_abs_controller.controller.Controller`, the kernel the ``cbm``
node runs, behind the node's :class:`~ebike_abs_controller.fault_monitor.FaultMonitor`, as the
node handles each sample:

* lock-step steps as :func:`~ebike_abs_controller.node_params.classify_step` sorts them: a
  repeated step (a retransmission) is answered with the same command and not replayed again; the
  first sample and step 0 again (a new episode) reset controller and monitor; an older step is
  processed but does not advance the step;
* the fault monitor checks each sample (stamp, speed, validity); a rejected sample restarts the
  controller, a fault commands APPLY. The sample stamps stand in for the node's clock (the bag's
  receive times are the recorder's, which may lag behind on a loaded machine);
* a gap between sample stamps longer than ``sensor_timeout_s`` raises the sensor timeout as the
  node's watchdog would have, and the step after the last answered one is answered with APPLY
  (the node's timeout command);
* the rear sample given with a front sample is the one the node pairs with it
  (:func:`~ebike_abs_tuner.wheel_streams.paired_rear_indices`: lock-step, the rear sample of the
  same step), none when it is older than the node's ``rear_timeout_s``.

Not replayed: the node's deadline monitor (it judges the wall-clock timing of the original
process; the recorded ``abs/status`` counts its misses).

Open loop: the replayed commands do not act on the wheel, which turned as recorded. A replay
with the settings the ride was recorded with therefore reproduces the recorded commands (the
controller is deterministic); with other settings it tells what that controller would have
commanded at the same wheel speeds, up to the first moment its commands differ (after that the
real wheel would have turned differently).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_RELEASE,
    PHASE_FAULT,
    PHASE_NAMES,
)
from ebike_abs_controller.controller import Controller, ControllerParams
from ebike_abs_controller.fault_monitor import FaultMonitor, FaultSettings
from ebike_abs_controller.node_params import StepKind, classify_step
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE, empty_samples
from ebike_abs_tuner.wheel_streams import RecordedRide, paired_rear_indices


@dataclass(frozen=True)
class ReplayTrace:
    """The replay, one entry per front sample answered (retransmits left out).

    Attributes
    ----------
    t_s : np.ndarray
        Shape (T,): sample stamp since the first front sample, s.
    step : np.ndarray
        Shape (T,), int64: the sample's step.
    command : np.ndarray
        Shape (T,), int64: replayed ValveCommand (APPLY, HOLD, RELEASE).
    phase : np.ndarray
        Shape (T,), int64: AbsStatus phase after the sample (FAULT while the fail-safe acts).
    front_speed_radps, rear_speed_radps : np.ndarray
        Shape (T,): measured speeds given to the controller (rear: NaN without a rear sample).
    wheel_deceleration_mps2 : np.ndarray
        Shape (T,): the controller's estimate of -omega_dot R.
    friction_estimate : np.ndarray or None
        Shape (T,): the controller's road friction estimate, None when it has none.
    recorded_command : np.ndarray or None
        Shape (T,), int64: the command recorded for the step (-1: none recorded); None when the
        bag holds no ValveCommand.
    """

    t_s: np.ndarray
    step: np.ndarray
    command: np.ndarray
    phase: np.ndarray
    front_speed_radps: np.ndarray
    rear_speed_radps: np.ndarray
    wheel_deceleration_mps2: np.ndarray
    friction_estimate: np.ndarray | None
    recorded_command: np.ndarray | None

    @property
    def release_starts(self) -> np.ndarray:
        """Indices where the replayed command switches to RELEASE (or starts in it)."""
        releasing = self.command == COMMAND_RELEASE
        previous = np.concatenate(([False], releasing[:-1]))
        return np.flatnonzero(releasing & ~previous)

    @property
    def command_match_fraction(self) -> float | None:
        """Fraction of the steps with a recorded command where the replay commands the same."""
        if self.recorded_command is None:
            return None
        compared = self.recorded_command >= 0
        if not compared.any():
            return None
        return float(np.mean(self.command[compared] == self.recorded_command[compared]))

    @property
    def first_differing_command_s(self) -> float | None:
        """Time of the first step whose replayed command is not the recorded one (None: none)."""
        if self.recorded_command is None:
            return None
        differs = (self.recorded_command >= 0) & (self.command != self.recorded_command)
        return round(float(self.t_s[np.argmax(differs)]), 6) if differs.any() else None

    def summary(self) -> dict[str, object]:
        """JSON-ready figures: ``samples``, ``releases``, ``command_match_fraction``, ...."""
        starts = self.release_starts
        release_times_s = [round(float(t), 6) for t in self.t_s[starts]]
        recorded = self.recorded_command
        compared = 0 if recorded is None else int(np.count_nonzero(recorded >= 0))
        friction = self.friction_estimate
        final_friction = None
        if friction is not None and friction.size and math.isfinite(friction[-1]):
            final_friction = float(friction[-1])
        phases = {
            name: int(np.count_nonzero(self.phase == code)) for code, name in enumerate(PHASE_NAMES)
        }
        return {
            'samples': int(self.t_s.size),
            'duration_s': float(self.t_s[-1]) if self.t_s.size else 0.0,
            'releases': int(starts.size),
            'release_times_s': release_times_s,
            'first_release_s': release_times_s[0] if release_times_s else None,
            'command_match_fraction': self.command_match_fraction,
            'commands_compared': compared,
            'first_differing_command_s': self.first_differing_command_s,
            'recorded_releases': None if recorded is None else _release_count(recorded),
            'phase_samples': phases,
            'friction_estimate_final': final_friction,
        }


def _release_count(commands: np.ndarray) -> int:
    """Switches into RELEASE of a command sequence (-1 entries: nothing recorded, skipped)."""
    known = commands[commands >= 0]
    releasing = known == COMMAND_RELEASE
    return int(np.count_nonzero(releasing & ~np.concatenate(([False], releasing[:-1]))))


def replay_ride(
    ride: RecordedRide,
    params: ControllerParams,
    fault_settings: FaultSettings,
    rear_timeout_s: float = math.inf,
) -> ReplayTrace:
    """Replay ``ride`` through the controller with ``params`` (module docstring).

    Parameters
    ----------
    ride : RecordedRide
        The recorded streams (:func:`ebike_abs_tuner.wheel_streams.read_ride`).
    params : ControllerParams
        Controller settings (kind ``cbm``: the node's controller).
    fault_settings : FaultSettings
        The node's ``sensor_timeout_s`` and ``fault_recovery_samples``.
    rear_timeout_s : float
        The node's ``rear_timeout_s``: a rear sample older than this is not used.

    Returns
    -------
    ReplayTrace
        One entry per answered front sample.
    """
    front = ride.front
    controller = Controller(params)
    monitor = FaultMonitor(fault_settings)
    rear_index = (
        paired_rear_indices(front, ride.rear, rear_timeout_s)
        if ride.rear is not None
        else np.full(len(front), -1)
    )
    front_sample = np.zeros(1, dtype=WHEEL_SAMPLE_DTYPE)
    rear_sample = np.zeros(1, dtype=WHEEL_SAMPLE_DTYPE)
    no_rear = empty_samples(1)
    recorded = ride.commands.by_step() if ride.commands is not None else None
    has_friction = hasattr(controller, 'friction_estimate')
    rows: list[tuple[float, ...]] = []
    last_step: int | None = None
    failsafe_step: int | None = None
    for index in range(len(front)):
        step = int(front.step[index])
        kind = classify_step(step, last_step)
        if kind == StepKind.REPEAT:
            continue
        if kind == StepKind.RESET:
            controller.reset()
            monitor.reset()
            failsafe_step = None
        stamp_s = float(front.stamp_s[index])
        if monitor.check_timeout(stamp_s) and last_step is not None:
            controller.reset()  # the node's watchdog fired during the gap before this sample
            failsafe_step = last_step + 1
        front_sample[0] = front.samples[index]
        rear = no_rear
        if rear_index[index] >= 0:
            rear_sample[0] = ride.rear.samples[rear_index[index]]
            rear = rear_sample
        sample = front_sample[0]
        omega_radps, valid = float(sample['speed_radps']), bool(sample['valid'])
        if monitor.check_sample(stamp_s, omega_radps, valid, stamp_s):
            controller.step(stamp_s, front_sample, rear)
        else:
            controller.reset()
        if monitor.faulted or step == failsafe_step:
            command = COMMAND_APPLY
        else:
            command = controller.command
        if kind != StepKind.STALE:
            last_step = step
        rows.append(
            (
                stamp_s,
                step,
                command,
                PHASE_FAULT if monitor.faulted else controller.phase,
                float(sample['speed_radps']),
                float(rear[0]['speed_radps']),
                controller.wheel_deceleration_mps2,
                float(controller.friction_estimate) if has_friction else math.nan,
                -1 if recorded is None else recorded.get(step, -1),
            )
        )
    columns = np.array(rows, dtype=float).reshape(-1, 9)
    t_s = columns[:, 0] - (columns[0, 0] if len(rows) else 0.0)
    return ReplayTrace(
        t_s=t_s,
        step=columns[:, 1].astype(np.int64),
        command=columns[:, 2].astype(np.int64),
        phase=columns[:, 3].astype(np.int64),
        front_speed_radps=columns[:, 4],
        rear_speed_radps=columns[:, 5],
        wheel_deceleration_mps2=columns[:, 6],
        friction_estimate=columns[:, 7] if has_friction else None,
        recorded_command=columns[:, 8].astype(np.int64) if recorded is not None else None,
    )
