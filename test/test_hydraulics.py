"""Caliper pressure core (thesis section 2.5): 110 bar/s via the valves, never above the lever."""

from __future__ import annotations

import numpy as np
import pytest

from ebike_abs_controller.bike_parameters import load_bike_params
from ebike_abs_plant.hydraulics import caliper_pressure_step

STEP_S = 1e-4


@pytest.fixture(scope='module')
def rate_barps() -> float:
    return load_bike_params().brake.pressure_rate_barps


def integrate(pressure_bar, lever_bar, hold_open, release_open, rate_barps, duration_s):
    pressures = [pressure_bar]
    for _ in range(round(duration_s / STEP_S)):
        pressure_bar = caliper_pressure_step(
            pressure_bar, lever_bar, hold_open, release_open, rate_barps, STEP_S
        )
        pressures.append(pressure_bar)
    return np.array(pressures)


def test_rate_is_the_thesis_value(rate_barps):
    assert rate_barps == 110.0


def test_apply_ramps_to_the_lever_pressure(rate_barps):
    pressures = integrate(0.0, 70.0, True, False, rate_barps, 1.0)
    time_s = np.arange(pressures.size) * STEP_S
    np.testing.assert_allclose(pressures, np.minimum(rate_barps * time_s, 70.0), atol=1e-9)
    reached_s = time_s[np.argmax(pressures >= 70.0 - 1e-9)]
    assert reached_s == pytest.approx(70.0 / 110.0, abs=STEP_S)


def test_release_falls_at_the_rate_and_stops_at_zero(rate_barps):
    for hold_open in (False, True):  # an open release valve wins over the hold valve
        pressures = integrate(50.0, 70.0, hold_open, True, rate_barps, 0.6)
        time_s = np.arange(pressures.size) * STEP_S
        np.testing.assert_allclose(
            pressures, np.maximum(50.0 - rate_barps * time_s, 0.0), atol=1e-9
        )


def test_both_closed_holds(rate_barps):
    pressures = integrate(33.0, 70.0, False, False, rate_barps, 0.5)
    assert np.all(pressures == 33.0)


@pytest.mark.parametrize('hold_open', [True, False])
def test_never_above_the_lever(rate_barps, hold_open):
    # the rider eases the lever: the caliper follows it down, whatever the hold valve does
    assert caliper_pressure_step(60.0, 40.0, hold_open, False, rate_barps, STEP_S) == 40.0
    pressures = integrate(0.0, 20.0, True, False, rate_barps, 0.5)
    assert pressures.max() == pytest.approx(20.0)


def test_never_negative(rate_barps):
    assert caliper_pressure_step(0.001, 70.0, False, True, rate_barps, 0.1) == 0.0
    assert caliper_pressure_step(5.0, 0.0, True, False, rate_barps, STEP_S) == 0.0
