"""Fail-safe supervision of the wheel-speed stream for the ``cbm`` node (ROS-free).

While a fault is active the node commands APPLY: the modulator passes the rider's lever pressure
straight to the caliper, i.e. plain braking without ABS, as production e-bike ABS units do when
their wheel-speed signal is implausible. Faults (codes = ``ebike_abs_msgs/AbsStatus`` FAULT_*):

* ``FAULT_INVALID_SAMPLE``: a sample flagged valid whose speed is NaN, infinite or negative, or
  whose time stamp is not finite. The sample is rejected and counted.
* ``FAULT_OUT_OF_ORDER``: a sample stamped no later than the sample before it (duplicate or
  reordered message, or a restarted sender). It is rejected and counted, and becomes the
  reference for the next sample, so a restarted time base is accepted from its second sample on.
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
FAULT_NAMES = ('NONE', 'SENSOR_TIMEOUT', 'INVALID_SAMPLE', 'OUT_OF_ORDER')

_TIME_EPS_S = 1e-9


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
        self._previous_stamp_s = -math.inf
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
        previous_s = self._previous_stamp_s
        self._previous_stamp_s = stamp_s
        if stamp_s <= previous_s:
            self.rejected_count += 1
            self._raise(
                FAULT_OUT_OF_ORDER,
                f'wheel-speed sample stamped {stamp_s:.6f} s, not later than the previous one '
                f'at {previous_s:.6f} s',
            )
            return False
        if valid and not (math.isfinite(omega_radps) and omega_radps >= 0.0):
            self.rejected_count += 1
            self._raise(
                FAULT_INVALID_SAMPLE,
                f'wheel speed {omega_radps!r} rad/s at {stamp_s:.6f} s is not a finite, '
                'non-negative number',
            )
            return False
        if valid:
            self._last_valid_receipt_s = receipt_s
            if self.faulted:
                self._good_samples += 1
                if self._good_samples >= self.settings.fault_recovery_samples:
                    self.fault_code = FAULT_NONE
                    self.fault_text = ''
        return True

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
