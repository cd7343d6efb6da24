"""Tests of the fail-safe supervision of the wheel-speed stream (ROS-free core of the cbm node)."""

import math

import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.fault_monitor import (
    FAULT_INVALID_SAMPLE,
    FAULT_NONE,
    FAULT_OUT_OF_ORDER,
    FAULT_SENSOR_TIMEOUT,
    MAX_STAMP_LEAD_S,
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
    assert f'{stamp:.6f} s, not later than the newest accepted one at 0.004000 s' in mon.fault_text
    assert mon.rejected_count == 1


def test_a_stale_sample_does_not_become_the_reference():
    mon = monitor(recovery=3)
    feed(mon, 0, 600)  # newest accepted: 599 ms
    # one sample 0.5 s in the past, then one still older than the newest accepted: both rejected
    assert not mon.check_sample(0.099, 20.0, True, 0.6)
    assert not mon.check_sample(0.300, 20.0, True, 0.6)
    assert 'not later than the newest accepted one at 0.599000 s' in mon.fault_text
    assert feed(mon, 600, 3) == [True, True, True]
    assert not mon.faulted and mon.rejected_count == 2


def test_a_sample_stamped_far_in_the_future_is_rejected_and_the_next_one_accepted():
    mon = monitor(recovery=2)
    feed(mon, 0, 10)
    assert not mon.check_sample(1000.010, 20.0, True, 0.010)
    assert mon.fault_code == FAULT_OUT_OF_ORDER
    assert f'received 0.001000 s after it (a stamp may lead by at most {MAX_STAMP_LEAD_S:g} s)' in (
        mon.fault_text
    )
    assert feed(mon, 11, 2) == [True, True]  # the correct stamps go on
    assert not mon.faulted and mon.rejected_count == 1


def test_the_forward_bound_follows_the_receipt_time():
    mon = monitor()
    feed(mon, 0, 10)  # newest accepted at 9 ms, received at 9 ms
    lead_limit_s = 0.009 + MAX_STAMP_LEAD_S
    assert not mon.check_sample(lead_limit_s + 0.001, 20.0, True, 0.009)  # just beyond
    assert mon.check_sample(lead_limit_s - 0.001, 20.0, True, 0.009)  # just within: jitter
    # a dropout of 2.5 s: stamps and receipts advance together, accepted whatever its length
    assert mon.check_sample(3.5, 20.0, True, 3.5)
    # a burst queued on the way: 50 samples received at the same instant, 1 ms apart
    assert all(mon.check_sample(3.5 + k * PERIOD_S, 20.0, True, 3.6) for k in range(1, 51))
    assert mon.rejected_count == 1


@pytest.mark.parametrize('new_base_s', [0.0, 50.0])  # restarted at 0; clock set forward
def test_a_new_time_base_is_adopted_after_a_run_of_ordered_samples(new_base_s):
    mon = monitor(recovery=3)
    feed(mon, 100, 10)  # stamps and receipts 0.100-0.109 s
    accepted = [
        mon.check_sample(new_base_s + k * PERIOD_S, 20.0, True, 0.110 + k * PERIOD_S)
        for k in range(6)
    ]
    # two rejected, the third of the run is adopted; two more accepted samples clear the fault
    assert accepted == [False, False, True, True, True, True]
    assert not mon.faulted and mon.rejected_count == 2


def test_stale_samples_between_good_ones_never_form_a_new_time_base():
    mon = monitor(recovery=2)
    feed(mon, 500, 10)
    results = []
    for k in range(510, 530):  # a delayed copy of the stream interleaved with the live one
        results.append(mon.check_sample((k - 400) * PERIOD_S, 20.0, True, k * PERIOD_S))
        results.append(mon.check_sample(k * PERIOD_S, 20.0, True, k * PERIOD_S))
    assert results == [False, True] * 20
    assert mon.rejected_count == 20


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
