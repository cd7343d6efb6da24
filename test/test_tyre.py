"""Pacejka Magic Formula core (thesis eq. 2.13, table 2.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.tyre import (
    SURFACES,
    TyreCoefficients,
    friction_and_slope,
    friction_coefficient,
    friction_coefficient_array,
    load_tyre_table,
    tyre_for_surface,
)

# table 2.2
THESIS_TABLE = {
    'dry': (10.0, 1.9, 1.0, 0.97),
    'wet': (9.0, 2.3, 0.82, 1.0),
    'snow': (5.0, 2.0, 0.3, 1.0),
    'ice': (4.0, 2.0, 0.1, 1.0),
}


@pytest.fixture(scope='module')
def table() -> dict[str, TyreCoefficients]:
    return load_tyre_table()


def analytic_peak_slip(tyre: TyreCoefficients) -> float:
    """Braking slip where C atan(inner) = -pi/2, i.e. inner(k) = -tan(pi / (2 C))."""
    target = -math.tan(math.pi / (2.0 * tyre.C))

    def inner(slip: float) -> float:
        b_slip = tyre.B * slip
        return b_slip - tyre.E * (b_slip - math.atan(b_slip)) - target

    return brentq(inner, -1.0, 0.0, xtol=1e-14)


def test_table_is_the_thesis_table(table):
    assert set(table) == set(SURFACES)
    for surface, coefficients in THESIS_TABLE.items():
        assert table[surface].as_array().tolist() == list(coefficients)


@pytest.mark.parametrize('surface', SURFACES)
def test_peak_slip_and_force(table, surface):
    tyre = table[surface]
    slip, mu = tyre.peak()
    assert -1.0 < slip < 0.0 and mu < 0.0  # braking: negative slip and force
    assert slip == pytest.approx(analytic_peak_slip(tyre), abs=1e-4)
    assert mu == pytest.approx(-tyre.D, rel=1e-6)  # sin(-pi/2) D: the peak force is D F_z
    assert friction_and_slope(slip, tyre.as_array())[1] == pytest.approx(0.0, abs=1e-3)


def test_peak_slips_order_with_grip(table):
    peaks = {surface: table[surface].peak() for surface in SURFACES}
    # the thesis's reference slip -0.1 (section 2.5) lies near the wet peak; low grip peaks later
    assert peaks['wet'][0] == pytest.approx(-0.1175, abs=1e-3)
    assert peaks['dry'][0] == pytest.approx(-0.1802, abs=1e-3)
    assert peaks['snow'][0] < peaks['dry'][0] < peaks['wet'][0]
    assert peaks['ice'][0] < peaks['snow'][0]
    forces = [peaks[surface][1] for surface in SURFACES]
    assert forces == sorted(forces)  # dry strongest (most negative), ice weakest


@pytest.mark.parametrize('surface', SURFACES)
def test_force_shape(table, surface):
    tyre = table[surface].as_array()
    slip_peak = table[surface].peak()[0]
    assert friction_coefficient(0.0, tyre) == 0.0
    rising = np.linspace(slip_peak, 0.0, 200)
    mu = friction_coefficient_array(rising, tyre)
    assert np.all(np.diff(mu) > 0.0)  # |F_x| grows monotonically up to the peak
    # odd in the slip: driving gives the opposite force
    assert friction_coefficient(0.05, tyre) == pytest.approx(-friction_coefficient(-0.05, tyre))
    locked = friction_coefficient(-1.0, tyre)
    assert -table[surface].D <= locked < 0.0


@pytest.mark.parametrize('surface', SURFACES)
def test_slope_is_the_derivative(table, surface):
    tyre = table[surface].as_array()
    step = 1e-6
    for slip in np.linspace(-1.0, 0.2, 25):
        numeric = (
            friction_coefficient(slip + step, tyre) - friction_coefficient(slip - step, tyre)
        ) / (2.0 * step)
        value, slope = friction_and_slope(slip, tyre)
        assert slope == pytest.approx(numeric, rel=1e-5, abs=1e-6)
        assert value == friction_coefficient(slip, tyre)  # bit for bit: the plant uses either


def test_unknown_surface_names_the_value(table):
    with pytest.raises(ConfigError, match="'mud'.*known"):
        tyre_for_surface('mud', table)


def test_bad_coefficients_are_refused(tmp_path):
    path = tmp_path / 'tyres.yaml'
    path.write_text('surfaces:\n  dry: {B: -1.0, C: 1.9, D: 1.0, E: 0.97}\n')
    with pytest.raises(ConfigError, match=r'dry\.B: -1\.0 must be greater than 0'):
        load_tyre_table(path)
