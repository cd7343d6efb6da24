"""Fail-safe supervision of the wheel-speed stream for the ``cbm`` node (ROS-free).

While a fault is active the node commands APPLY: the modulator passes the rider's lever pressure
straight to the caliper, i.e. plain braking without ABS, as production e-bike ABS units do when
their wheel-speed signal is implausible. Faults (codes = ``ebike_abs_msgs/AbsStatus`` FAULT_*):

* ``FAULT_INVALID_SAMPLE``: a sample flagged valid whose speed is NaN, infinite or negative, or
  whose time stamp is not finite. The sample is rejected and counted.
* ``FAULT_OUT_OF_ORDER``: a sample whose stamp does not fit the stream. Stamps are checked
  against the newest *accepted* stamp, never against a rejected sample, so one bad stamp cannot
  move the reference:

  - stamped no later than the newest accepted sample (a duplicate, a reordered or a stale
    message, or a restarted sender);
  - stamped too far ahead (a corrupt stamp, e.g. 1000 s in the future): the stamp may advance
    over the newest accepted one by at most the receipt time that passed since that sample plus
    :data:`MAX_STAMP_LEAD_S` (1 s). A dropout of any length stays accepted, since its stamps
    and its receipts advance together.

  Such a sample is rejected and counted. A sender whose time base really changed (restarted at
  0, or its clock set) is adopted once ``fault_recovery_samples`` consecutive rejected samples
  (at least 2) are in order among themselves (each later than the one before it, within the
  same lead bound):
  from then on its stamps are the reference, and the fault clears after another
  ``fault_recovery_samples`` accepted samples. A lone stale or future sample never forms such a
  run, since the next good sample is accepted and breaks it.
* ``FAULT_SENSOR_TIMEOUT``: no valid sample received for longer than ``sensor_timeout_s``
  (checked by :meth:`FaultMonitor.check_timeout`, which the node calls from a timer). Armed by
  the first valid sample, so a node started before its sensor reports no fault.

A fault clears after ``fault_recovery_samples`` consecutive accepted valid samples. Samples flagged
invalid by the sensor itself (e.g. a tone wheel before its second edge) are not faults: they are
accepted as a sign of life of the stream but carry no speed, so they neither refresh the timeout
nor count toward recovery.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ebike_abs_controller.config import bounded
from ebike_abs_controller.gain_table import check_fields

FAULT_NONE = 0
FAULT_SENSOR_TIMEOUT = 1
FAULT_INVALID_SAMPLE = 2
FAULT_OUT_OF_ORDER = 3
FAULT_IMPLAUSIBLE_SAMPLE = 5  # raised by the plausibility gate (plausibility_gate.py)
FAULT_DEADLINE_MISSED = 6  # raised by the deadline watch (deadline_monitor.py)
#: Name of every AbsStatus fault code (4 is not a fault code), for logs and /diagnostics
FAULT_NAMES = {
    FAULT_NONE: 'NONE',
    FAULT_SENSOR_TIMEOUT: 'SENSOR_TIMEOUT',
    FAULT_INVALID_SAMPLE: 'INVALID_SAMPLE',
    FAULT_OUT_OF_ORDER: 'OUT_OF_ORDER',
    FAULT_IMPLAUSIBLE_SAMPLE: 'IMPLAUSIBLE_SAMPLE',
    FAULT_DEADLINE_MISSED: 'DEADLINE_MISSED',
}

_TIME_EPS_S = 1e-9
#: How much later than the receipt times suggest a stamp may be, s (module docstring): the
#: stamp of a sample may lead the newest accepted stamp by the receipt time passed since that
#: sample plus this. 1 s covers delivery jitter and queueing (a sample stuck in a queue arrives
#: with the same stamp gap but a shorter receipt gap) and a sender whose clock runs ahead of
#: the node's for a while (simulated time read from /clock a little late); a corrupt stamp
#: (e.g. 1000 s ahead) is far beyond it.
MAX_STAMP_LEAD_S = 1.0


@dataclass(frozen=True)
class FaultSettings:
    """Limits of the wheel-speed supervision (values: the ``cbm`` node's ``cbm.params.yaml``).

    Attributes
    ----------
    sensor_timeout_s : float
        Longest tolerated time without a valid sample (e.g. 50 ms: 50 samples at 1 kHz).
    fault_recovery_samples : int
        Consecutive valid samples that clear a fault; best at least the estimator window, so
        the acceleration estimate is complete when control resumes.
    """

    sensor_timeout_s: float = bounded(0.0, 60.0, strict_min=True)
    fault_recovery_samples: int = bounded(1, 100000)

    def __post_init__(self) -> None:
        check_fields(self, 'fault monitor')


class FaultMonitor:
    """Validates samples, watches the sensor timeout and holds the current fault.

    Parameters
    ----------
    settings : FaultSettings
        Timeout and recovery count; :attr:`settings` may be replaced at run time.
    """

    def __init__(self, settings: FaultSettings) -> None:
        self.settings = settings
        self.rejected_count = 0
        self.reset()

    def reset(self) -> None:
        """Start over: no fault, nothing received (the rejected count is kept)."""
        self.fault_code = FAULT_NONE
        self.fault_text = ''
        self._newest_stamp_s = -math.inf  # newest accepted stamp
        self._newest_receipt_s = -math.inf  # when that sample was received
        self._candidate_stamp_s = -math.inf  # newest of the current run of rejected stamps
        self._candidate_receipt_s = -math.inf
        self._candidate_samples = 0  # length of that run (a new time base once it is long)
        self._last_valid_receipt_s: float | None = None
        self._good_samples = 0

    @property
    def faulted(self) -> bool:
        """Whether a fault is active (the node then commands APPLY)."""
        return self.fault_code != FAULT_NONE

    def _raise(self, code: int, text: str) -> None:
        self.fault_code = code
        self.fault_text = text
        self._good_samples = 0

    def check_sample(
        self, stamp_s: float, omega_radps: float, valid: bool, receipt_s: float
    ) -> bool:
        """Validate one sample; returns whether the controller may use it.

        Parameters
        ----------
        stamp_s : float
            The sample's time stamp (sensor clock).
        omega_radps : float
            Its wheel speed (only checked when ``valid``).
        valid : bool
            The sensor's own validity flag.
        receipt_s : float
            When it was received, on the clock :meth:`check_timeout` is given.
        """
        if not math.isfinite(stamp_s):
            self.rejected_count += 1
            self._raise(FAULT_INVALID_SAMPLE, f'wheel-speed sample stamp {stamp_s!r} is not finite')
            return False
        order_problem = self._order_problem(stamp_s, receipt_s)
        if order_problem is not None and not self._adopts_time_base(stamp_s, receipt_s):
            self.rejected_count += 1
            self._raise(FAULT_OUT_OF_ORDER, order_problem)
            return False
        if valid and not (math.isfinite(omega_radps) and omega_radps >= 0.0):
            self.rejected_count += 1
            self._raise(
                FAULT_INVALID_SAMPLE,
                f'wheel speed {omega_radps!r} rad/s at {stamp_s:.6f} s is not a finite, '
                'non-negative number',
            )
            return False
        self._newest_stamp_s, self._newest_receipt_s = stamp_s, receipt_s
        self._candidate_samples = 0
        if valid:
            self._last_valid_receipt_s = receipt_s
            if self.faulted:
                self._good_samples += 1
                if self._good_samples >= self.settings.fault_recovery_samples:
                    self.fault_code = FAULT_NONE
                    self.fault_text = ''
        return True

    def _order_problem(self, stamp_s: float, receipt_s: float) -> str | None:
        """Why ``stamp_s`` does not follow the newest accepted stamp (None: it does)."""
        newest_s = self._newest_stamp_s
        if stamp_s <= newest_s:
            return (
                f'wheel-speed sample stamped {stamp_s:.6f} s, not later than the newest accepted '
                f'one at {newest_s:.6f} s'
            )
        lead_s = _stamp_lead_s(stamp_s, receipt_s, newest_s, self._newest_receipt_s)
        if lead_s > MAX_STAMP_LEAD_S:
            return (
                f'wheel-speed sample stamped {stamp_s:.6f} s, {stamp_s - newest_s:.6f} s after '
                f'the newest accepted one at {newest_s:.6f} s but received '
                f'{receipt_s - self._newest_receipt_s:.6f} s after it (a stamp may lead by at '
                f'most {MAX_STAMP_LEAD_S:g} s)'
            )
        return None

    def _adopts_time_base(self, stamp_s: float, receipt_s: float) -> bool:
        """Extend the run of rejected, mutually ordered stamps; True once it is a new time base."""
        lead_s = _stamp_lead_s(
            stamp_s, receipt_s, self._candidate_stamp_s, self._candidate_receipt_s
        )
        in_order = self._candidate_samples > 0 and (
            stamp_s > self._candidate_stamp_s and lead_s <= MAX_STAMP_LEAD_S
        )
        self._candidate_samples = self._candidate_samples + 1 if in_order else 1
        self._candidate_stamp_s, self._candidate_receipt_s = stamp_s, receipt_s
        return self._candidate_samples >= max(self.settings.fault_recovery_samples, 2)

    def check_timeout(self, now_s: float) -> bool:
        """Raise FAULT_SENSOR_TIMEOUT if no valid sample came for too long; True when raised now."""
        if self._last_valid_receipt_s is None or self.fault_code == FAULT_SENSOR_TIMEOUT:
            return False
        silence_s = now_s - self._last_valid_receipt_s
        if silence_s <= self.settings.sensor_timeout_s + _TIME_EPS_S:
            return False
        self._raise(
            FAULT_SENSOR_TIMEOUT,
            f'no valid wheel-speed sample for {silence_s:.3f} s '
            f'(sensor_timeout_s {self.settings.sensor_timeout_s:g})',
        )
        return True


def _stamp_lead_s(
    stamp_s: float, receipt_s: float, since_stamp_s: float, since_receipt_s: float
) -> float:
    """How much more the stamp advanced than the receipt time since the reference sample, s."""
    if not math.isfinite(since_stamp_s):
        return 0.0  # no reference yet: any first stamp is fine
    return (stamp_s - since_stamp_s) - max(receipt_s - since_receipt_s, 0.0)
