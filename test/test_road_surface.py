"""Road surface along the road (μ-jumps): validation, the segment table and its lookup."""

import math

import numpy as np
import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.tyre import load_tyre_table
from ebike_abs_plant.road_surface import (
    check_mu_jumps,
    format_mu_jumps,
    parse_mu_jumps,
    segment_index,
    segment_table,
    surface_segments,
)
from ebike_abs_plant.scenario import load_simulation_settings


def test_mu_jumps_parse_and_format_round_trip():
    jumps = parse_mu_jumps('2.0:ice, 6.5:wet')
    assert jumps == ((2.0, 'ice'), (6.5, 'wet'))
    assert parse_mu_jumps(format_mu_jumps(jumps)) == jumps
    assert parse_mu_jumps('') == ()
    assert check_mu_jumps([[1, 'snow'], '3:dry']) == ((1.0, 'snow'), (3.0, 'dry'))


@pytest.mark.parametrize(
    ('jumps', 'message'),
    [
        ('4.0:mud', "unknown surface 'mud'"),
        ('4.0ice', 'expected X_M:SURFACE'),
        ('x:ice', "position 'x' is not a number"),
        ('0.0:ice', 'must be > 0'),
        ('nan:ice', 'must be > 0'),
        ('3.0:ice,2.0:wet', 'positions must increase'),
        ('3.0:ice,3.0:wet', 'positions must increase'),
        ([(1.0, 'ice', 2)], 'expected (x_m, surface)'),
    ],
)
def test_bad_mu_jumps_name_the_value(jumps, message):
    with pytest.raises(ConfigError, match=message.replace('(', r'\(').replace(')', r'\)')):
        check_mu_jumps(jumps)
    default = load_simulation_settings().default_scenario
    with pytest.raises(ConfigError):
        default.with_changes(mu_jumps=jumps)


def test_scenario_surfaces_and_substeps():
    settings = load_simulation_settings()
    scenario = settings.default_scenario.with_changes(surface='ice', mu_jumps='2.0:wet')
    assert scenario.mu_jumps == ((2.0, 'wet'),) and scenario.surfaces == ('ice', 'wet')
    # ice alone needs 4 substeps per period, wet 10: the episode takes the finer step
    assert settings.substeps('ice') < settings.substeps('wet') == settings.substeps_for(scenario)


def test_segment_lookup_follows_the_front_contact():
    table = load_tyre_table()
    segments = segment_table([('wet', ((2.0, 'ice'), (6.0, 'wet'))), ('dry', ())], table)
    assert segments.shape == (2, 3)
    np.testing.assert_array_equal(segments[0]['start_m'], [0.0, 2.0, 6.0])
    assert segments[1]['start_m'][0] == 0.0 and np.all(np.isinf(segments[1]['start_m'][1:]))
    np.testing.assert_array_equal(segments[0, 1]['tyre'], table['ice'].as_array())
    assert segments[0]['peak_friction'] == pytest.approx([0.82, 0.1, 0.82], abs=1e-6)
    for position_m, expected in [(0.0, 0), (1.999, 0), (2.0, 1), (5.9, 1), (6.0, 2), (99.0, 2)]:
        assert segment_index(segments[0], position_m) == expected
    assert segment_index(segments[1], 1e6) == 0
    with pytest.raises(ValueError, match='do not fit'):
        surface_segments('wet', ((1.0, 'ice'),), table, width=1)
    assert math.isinf(surface_segments('wet', (), table, width=2)['start_m'][1])
