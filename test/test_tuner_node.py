"""The ``tuner`` node in-process: GA on the batch runner, one GenerationReport per generation."""

import math

import pytest
from rclpy.exceptions import InvalidParameterValueException
from rclpy.parameter import Parameter
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

from ebike_abs_controller.config import ConfigError
from ebike_abs_controller.gain_table import load_gain_table
from ebike_abs_msgs.msg import GenerationReport
from ebike_abs_tuner.tuner_node import TunerNode
from ros_helpers import spin_until


def overrides(**values):
    return [Parameter(name, value=value) for name, value in values.items()]


def test_tuner_reports_every_generation_and_writes_the_gain_table(
    ros_context, ros_executor, make_node, tmp_path
):
    reports = []
    listener = make_node('listener')
    listener.create_subscription(
        GenerationReport,
        'tuner/generation',
        reports.append,
        QoSProfile(
            depth=100,
            reliability=QoSReliabilityPolicy.RELIABLE,
            durability=QoSDurabilityPolicy.TRANSIENT_LOCAL,
        ),
    )
    node = TunerNode(
        context=ros_context,
        parameter_overrides=overrides(
            surfaces=['wet', 'snow'],
            population=8,
            generations=3,
            output_dir=str(tmp_path),
            recheck_on_graph=False,
            robust='none',
        ),
    )
    ros_executor.add_node(node)
    try:
        assert spin_until(ros_executor, lambda: node.done.is_set() and len(reports) >= 6, 60.0)
    finally:
        ros_executor.remove_node(node)
        node.destroy_node()
    assert node.failed is None
    assert [(r.surface, r.generation) for r in reports] == [
        ('wet', 1),
        ('wet', 2),
        ('wet', 3),
        ('snow', 1),
        ('snow', 2),
        ('snow', 3),
    ]
    last = reports[2]
    assert last.population_size == 8 and len(last.population) == 8 * len(last.gain_names)
    assert list(last.gain_names) == ['k1_mps2', 'release_delay_s']
    assert last.train_fitness == last.best_fitness and math.isnan(last.test_fitness)
    assert last.best_fitness <= min(last.fitness) + 1e-9
    assert reports[0].best_fitness >= last.best_fitness  # elitism: never worse
    table = load_gain_table(tmp_path / 'cbm_gains.yaml')
    assert set(table) == {'wet', 'snow'}
    assert table['wet'].k1_mps2 == pytest.approx(last.best_gains[0], abs=1e-3)


def test_tuner_refuses_out_of_range_parameters(ros_context):
    with pytest.raises(InvalidParameterValueException, match='population'):
        TunerNode(context=ros_context, parameter_overrides=overrides(population=1))


@pytest.mark.parametrize('gene_set', ['auto', 'lift_off'])
def test_tuner_refuses_the_gene_sets_that_tune_alone_tunes(ros_context, gene_set):
    with pytest.raises(ConfigError, match=f'tune --surfaces {gene_set}'):
        TunerNode(context=ros_context, parameter_overrides=overrides(surfaces=[gene_set]))
