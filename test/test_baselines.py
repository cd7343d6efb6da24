"""Tests of the reference controllers: none, bang-bang (eq. 2.17) and the peak-slip oracle."""

import math

import numpy as np
import pytest

from ebike_abs_controller.baselines import (
    LP_PEAK_SLIP,
    BaselineParams,
    bangbang_command,
    oracle_command,
)
from ebike_abs_controller.commands import (
    COMMAND_APPLY,
    COMMAND_HOLD,
    COMMAND_RELEASE,
    PHASE_APPLY,
    PHASE_HOLD,
    PHASE_PASSIVE,
    PHASE_RELEASE,
)
from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.controller import Controller, load_controller_settings
from ebike_abs_controller.tyre import TyreCoefficients, friction_coefficient, load_tyre_table
from ebike_abs_controller.wheel_sample import wheel_sample

PARAMS = BaselineParams(reference_slip=-0.1, peak_slip=-0.12, oracle_band=0.01).as_array()


@pytest.mark.parametrize(
    ('slip', 'command'),
    [
        (0.0, COMMAND_APPLY),
        (-0.05, COMMAND_APPLY),
        (-0.1, COMMAND_APPLY),
        (-0.1001, COMMAND_RELEASE),
        (-0.5, COMMAND_RELEASE),
        (-1.0, COMMAND_RELEASE),
        (math.nan, COMMAND_APPLY),
        (-math.inf, COMMAND_APPLY),
    ],
)
def test_bangbang_releases_below_the_reference_slip(slip, command):
    # eq. 2.17: dP/dt = -K sign(sigma_r - sigma): release when sigma is more negative than -0.1
    assert bangbang_command(slip, PARAMS) == command


@pytest.mark.parametrize(
    ('slip', 'command'),
    [
        (0.0, COMMAND_APPLY),
        (-0.1099, COMMAND_APPLY),
        (-0.1101, COMMAND_HOLD),
        (-0.12, COMMAND_HOLD),
        (-0.1299, COMMAND_HOLD),
        (-0.1301, COMMAND_RELEASE),
        (-0.9, COMMAND_RELEASE),
        (math.nan, COMMAND_APPLY),
    ],
)
def test_oracle_holds_the_slip_in_a_band_around_the_peak(slip, command):
    assert oracle_command(slip, PARAMS) == command


def test_oracle_target_is_the_magic_formula_peak_of_each_surface():
    # with E = 1, eq. 2.13 is D sin(C atan(atan(B k))): the peak is at atan(B k) = tan(pi / 2C)
    for name, tyre in load_tyre_table().items():
        params = BaselineParams.for_tyre(tyre, -0.1, 0.01)
        peak = params.as_array()[LP_PEAK_SLIP]
        mu_peak = friction_coefficient(peak, tyre.as_array())
        for slip in np.linspace(-1.0, 0.0, 101):
            assert friction_coefficient(slip, tyre.as_array()) >= mu_peak - 1e-12, name
        if tyre.E == 1.0:
            assert peak == pytest.approx(
                -math.tan(math.tan(math.pi / (2 * tyre.C))) / tyre.B, abs=1e-5
            )
        assert (params.reference_slip, params.oracle_band) == (-0.1, 0.01)
    dry = BaselineParams.for_tyre(TyreCoefficients(B=10.0, C=1.9, D=1.0, E=0.97), -0.1, 0.01)
    assert -0.2 < dry.peak_slip < -0.05


def test_none_kind_always_applies_and_is_passive():
    ctrl = Controller(load_controller_settings(surface='wet').controller_params('none'))
    for k in range(50):
        assert ctrl.step(k * 1e-3, wheel_sample(20.0 - k), true_slip=-0.9) == COMMAND_APPLY
        assert ctrl.phase == PHASE_PASSIVE
    assert ctrl.release_count == 0


def test_dispatch_runs_the_baselines_on_the_true_slip():
    slips = [-0.02, -0.05, -0.15, -0.2, -0.11, -0.05, -0.3, math.nan]
    bangbang = Controller(load_controller_settings(surface='wet').controller_params('bangbang'))
    commands = [
        bangbang.step(k * 1e-3, wheel_sample(19.0), true_slip=s) for k, s in enumerate(slips)
    ]
    r, a = COMMAND_RELEASE, COMMAND_APPLY
    assert commands == [a, a, r, r, r, a, r, a]
    assert bangbang.release_count == 2
    assert bangbang.phase == PHASE_APPLY
    oracle = Controller(load_controller_settings(surface='wet').controller_params('oracle'))
    peak = oracle.params.baseline.peak_slip  # wet: -tan(tan(pi / 4.6)) / 9
    assert peak == pytest.approx(-0.1175, abs=1e-4)
    phases = []
    for k, slip in enumerate([-0.05, peak, peak - 0.05, peak + 0.005, -0.02]):
        oracle.step(k * 1e-3, wheel_sample(19.0), true_slip=slip)
        phases.append(oracle.phase)
    assert phases == [PHASE_APPLY, PHASE_HOLD, PHASE_RELEASE, PHASE_HOLD, PHASE_APPLY]
    assert oracle.release_count == 1
    # the estimator runs for every kind (the status reports the wheel deceleration)
    assert oracle.omega_hat_radps == pytest.approx(19.0)


@pytest.mark.parametrize(
    ('field', 'value', 'message'),
    [
        ('reference_slip', 0.1, 'at most 0.0'),
        ('peak_slip', -1.5, 'at least -1.0'),
        ('oracle_band', math.nan, 'finite'),
        ('oracle_band', 'wide', "'wide'"),
    ],
)
def test_bad_baseline_settings_name_the_value(field, value, message):
    values = dict(reference_slip=-0.1, peak_slip=-0.12, oracle_band=0.01)
    values[field] = value
    with pytest.raises(ConfigError, match=f'{field}.*{message}'):
        BaselineParams(**values)
