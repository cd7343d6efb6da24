"""Scenario distribution of the robust tuner: seeded, reproducible, no leak into the test set."""

import dataclasses

import pytest

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.tyre import SURFACES
from ebike_abs_plant.scenario import load_simulation_settings
from ebike_abs_tuner.scenario_distribution import (
    check_disjoint,
    is_acceptance,
    sample_split,
    scenario_sets,
)
from ebike_abs_tuner.tuning import load_tuning_config


@pytest.fixture(scope='module')
def config():
    return load_tuning_config()


@pytest.fixture(scope='module')
def base():
    return load_simulation_settings().default_scenario


def test_sampling_is_seeded_and_reproducible(config, base):
    first = sample_split(config.train, SURFACES, base)
    again = sample_split(config.train, SURFACES, base)
    other = sample_split(dataclasses.replace(config.train, seed=7), SURFACES, base)
    assert first == again
    assert first['wet'] != other['wet']
    # a surface's draws do not depend on which other surfaces are tuned with it
    assert sample_split(config.train, ['snow'], base)['snow'] == first['snow']


def test_training_scenarios_cover_the_distribution(config, base):
    train = sample_split(config.train, SURFACES, base)
    for surface, scenarios in train.items():
        assert len(scenarios) >= 20
        assert all(s.surface == surface for s in scenarios)
        assert {s.road_class for s in scenarios} <= set(config.train.road_classes)
        for name in ('lever_pressure_bar', 'lever_rise_time_s', 'initial_speed_kmh', 'mass_scale'):
            low, high = getattr(config.train, name)
            assert all(low <= getattr(s, name) <= high for s in scenarios), name
        assert len({s.sensor_seed for s in scenarios}) == len(scenarios)
    jumps = [s for scenarios in train.values() for s in scenarios if s.mu_jumps]
    assert jumps and all(s.mu_jumps[0][1] != s.surface for s in jumps)


def test_train_and_test_never_share_a_road_or_a_scenario(config, base):
    sets = scenario_sets(config.train, config.test, SURFACES, base)
    for surface in SURFACES:
        train, test = sets.train[surface], sets.test[surface]
        assert not set(train) & set(test)
        profiled = {(s.road_class, s.seed) for s in train if s.road_class != 'flat'}
        assert not profiled & {(s.road_class, s.seed) for s in test}
        # a lever profile not in training, and issue 9's acceptance scenarios in the test set
        drawn = [s for s in test if not is_acceptance(s)]
        assert min(s.lever_rise_time_s for s in drawn) > max(s.lever_rise_time_s for s in train)
        accepted = [s for s in test if is_acceptance(s)]
        assert len(accepted) == 1 + 2 * config.test.acceptance_seeds
        assert {s.road_class for s in accepted} == {'flat', 'A', 'B'}


def test_overlapping_splits_are_refused(config):
    leaky = dataclasses.replace(config.test, road_seeds=(5000, 15000))
    with pytest.raises(ConfigError, match='leak'):
        check_disjoint(config.train, leaky)
    with pytest.raises(ConfigError, match='seeds'):
        check_disjoint(config.train, dataclasses.replace(config.test, seed=config.train.seed))
