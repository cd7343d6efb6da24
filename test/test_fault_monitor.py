"""Tests of the fail-safe supervision of the wheel-speed stream (ROS-free core of the cbm node)."""

import math

import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.fault_monitor import (
    FAULT_INVALID_SAMPLE,
    FAULT_NONE,
    FAULT_OUT_OF_ORDER,
    FAULT_SENSOR_TIMEOUT,
    FaultMonitor,
    FaultSettings,
)

PERIOD_S = 1e-3


def monitor(timeout_s=0.05, recovery=3):
    return FaultMonitor(FaultSettings(sensor_timeout_s=timeout_s, fault_recovery_samples=recovery))


def feed(mon, first_step, count, omega=20.0, valid=True):
    """Samples ``first_step .. first_step + count - 1``, received at their stamps."""
    return [
        mon.check_sample(k * PERIOD_S, omega, valid, k * PERIOD_S)
        for k in range(first_step, first_step + count)
    ]


def test_good_samples_raise_no_fault():
    mon = monitor()
    assert all(feed(mon, 0, 100))
    assert not mon.check_timeout(0.099 + 0.05)
    assert (mon.fault_code, mon.fault_text, mon.rejected_count) == (FAULT_NONE, '', 0)


def test_dropout_raises_a_timeout_and_valid_samples_clear_it():
    mon = monitor(timeout_s=0.05, recovery=3)
    feed(mon, 0, 10)  # last valid sample received at 9 ms
    assert not mon.check_timeout(0.059)  # 50 ms of silence: still tolerated
    assert mon.check_timeout(0.0595)
    assert mon.faulted and mon.fault_code == FAULT_SENSOR_TIMEOUT
    assert 'no valid wheel-speed sample for 0.050 s' in mon.fault_text
    assert not mon.check_timeout(0.2)  # raised once, stays raised
    assert feed(mon, 200, 2) == [True, True]
    assert mon.fault_code == FAULT_SENSOR_TIMEOUT  # 2 of 3 recovery samples
    feed(mon, 202, 1)
    assert not mon.faulted and mon.fault_text == ''
    assert mon.rejected_count == 0  # a dropout rejects nothing


def test_no_timeout_before_the_first_valid_sample():
    mon = monitor()
    assert not mon.check_timeout(100.0)
    # samples the sensor itself flags invalid (tone wheel before its 2nd edge) do not arm it
    assert all(feed(mon, 0, 5, omega=0.0, valid=False))
    assert not mon.check_timeout(100.0)
    assert not mon.faulted


@pytest.mark.parametrize('omega', [math.nan, math.inf, -math.inf, -0.5])
def test_invalid_speed_is_rejected_counted_and_faulted(omega):
    mon = monitor(recovery=2)
    feed(mon, 0, 5)
    assert not mon.check_sample(0.005, omega, True, 0.005)
    assert mon.fault_code == FAULT_INVALID_SAMPLE
    assert repr(omega) in mon.fault_text and 'rad/s' in mon.fault_text
    assert mon.rejected_count == 1
    assert feed(mon, 6, 1) == [True] and mon.faulted
    feed(mon, 7, 1)
    assert not mon.faulted


def test_invalid_flagged_sample_speed_is_not_judged():
    mon = monitor()
    assert mon.check_sample(0.0, math.nan, False, 0.0)
    assert not mon.faulted and mon.rejected_count == 0


@pytest.mark.parametrize('stamp', [0.004, 0.002])  # duplicate and older stamp
def test_out_of_order_stamp_is_rejected(stamp):
    mon = monitor(recovery=2)
    feed(mon, 0, 5)  # last stamp 4 ms
    assert not mon.check_sample(stamp, 20.0, True, 0.005)
    assert mon.fault_code == FAULT_OUT_OF_ORDER
    assert f'{stamp:.6f} s, not later than the previous one at 0.004000 s' in mon.fault_text
    assert mon.rejected_count == 1


def test_restarted_time_base_recovers_from_its_second_sample():
    mon = monitor(recovery=3)
    feed(mon, 100, 10)
    # the sender restarts at 0: the first sample is out of order, the next ones are accepted
    assert feed(mon, 0, 4) == [False, True, True, True]
    assert not mon.faulted and mon.rejected_count == 1


def test_non_finite_stamp_is_rejected():
    mon = monitor()
    assert not mon.check_sample(math.nan, 20.0, True, 0.0)
    assert mon.fault_code == FAULT_INVALID_SAMPLE and 'stamp nan' in mon.fault_text
    assert mon.check_sample(0.001, 20.0, True, 0.001)  # nan did not become the reference


def test_a_new_fault_restarts_the_recovery():
    mon = monitor(recovery=3)
    feed(mon, 0, 3)
    mon.check_sample(0.003, math.nan, True, 0.003)
    feed(mon, 4, 2)
    mon.check_sample(0.006, -1.0, True, 0.006)
    feed(mon, 7, 2)
    assert mon.faulted and mon.rejected_count == 2
    feed(mon, 9, 1)
    assert not mon.faulted


def test_reset_keeps_the_rejected_count():
    mon = monitor()
    feed(mon, 0, 3)
    mon.check_sample(0.003, -1.0, True, 0.003)
    mon.reset()
    assert not mon.faulted and mon.rejected_count == 1
    assert mon.check_sample(0.0, 20.0, True, 0.0)  # no previous stamp after a reset


@pytest.mark.parametrize(
    ('settings', 'message'),
    [
        ({'sensor_timeout_s': 0.0, 'fault_recovery_samples': 3}, 'sensor_timeout_s: 0.0'),
        ({'sensor_timeout_s': 0.05, 'fault_recovery_samples': 0}, 'fault_recovery_samples: 0'),
        ({'sensor_timeout_s': math.inf, 'fault_recovery_samples': 3}, 'finite'),
    ],
)
def test_bad_settings_name_the_value(settings, message):
    with pytest.raises(ConfigError, match=message):
        FaultSettings(**settings)
