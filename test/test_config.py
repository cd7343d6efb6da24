"""Tests of the typed YAML configuration loading (ebike_abs_controller.config)."""

from dataclasses import dataclass

import pytest

from ebike_abs_controller.config import ConfigError, bounded, from_mapping, load_yaml, parse_yaml


@dataclass(frozen=True)
class Limits:
    """A config section with a float and an int field."""

    top_speed_mps: float = bounded(0.0, 1e40)
    teeth: int = bounded(1, 1000)


@pytest.mark.parametrize(
    ('text', 'value'),
    [('1.0e30', 1e30), ('1e30', 1e30), ('1.0e+30', 1e30), ('2.5E-3', 2.5e-3), ('1e-3', 1e-3)],
)
def test_exponent_notation_is_a_number(tmp_path, text, value):
    path = tmp_path / 'limits.yaml'
    path.write_text(f'top_speed_mps: {text}  # m/s\nteeth: 48\n')
    limits = from_mapping(Limits, load_yaml(path), str(path))
    assert limits.top_speed_mps == value and isinstance(limits.top_speed_mps, float)


def test_plain_yaml_values_keep_their_types():
    data = parse_yaml('a: 12\nb: 1.5\nc: e3\nd: 1_000\ne: .inf\nf: wet\ng: 2026-01-01\n', 'x')
    assert data['a'] == 12 and isinstance(data['a'], int)
    assert data['b'] == 1.5 and data['c'] == 'e3' and data['d'] == 1000
    assert data['e'] == float('inf') and data['f'] == 'wet'


def test_a_whole_number_in_exponent_notation_fills_an_int_field(tmp_path):
    path = tmp_path / 'limits.yaml'
    path.write_text('top_speed_mps: 30.0\nteeth: 4.8e1\n')
    assert from_mapping(Limits, load_yaml(path), str(path)).teeth == 48


@pytest.mark.parametrize(
    ('text', 'key', 'first_line', 'line'),
    [
        ('teeth: 48\ntop_speed_mps: 30.0\nteeth: 36\n', 'teeth', 1, 3),
        ('wet:\n  k1_mps2: 17.6\n  k3_mps2: 17.6\n  k1_mps2: 30.0\n', 'k1_mps2', 2, 4),
    ],
)
def test_a_duplicate_key_is_refused_naming_it_and_its_lines(tmp_path, text, key, first_line, line):
    path = tmp_path / 'gains.yaml'
    path.write_text(text)
    with pytest.raises(ConfigError) as caught:
        load_yaml(path)
    message = str(caught.value)
    assert str(path) in message and f'duplicate key {key!r}' in message
    assert f'first given on line {first_line}' in message and f'(line {line},' in message
    assert '\n' not in message


def test_the_same_key_in_two_mappings_is_fine():
    assert parse_yaml('wet: {k1: 1.0}\nice: {k1: 2.0}\n', 'x') == {
        'wet': {'k1': 1.0},
        'ice': {'k1': 2.0},
    }


def test_a_merge_key_may_be_overridden():
    data = parse_yaml('base: &b {k1: 1.0, k3: 2.0}\nwet:\n  <<: *b\n  k1: 3.0\n', 'x')
    assert data['wet'] == {'k1': 3.0, 'k3': 2.0}


@pytest.mark.parametrize(
    ('content', 'message'),
    [
        (b'a: [1, 2\n', r"is not valid YAML: .*expected ','"),
        (b'\xff\xfe\x00binary', r'is not a text \(UTF-8\) file'),
        (b'- 1\n- 2\n', 'must hold a mapping, not list'),
    ],
)
def test_a_malformed_file_is_one_line_naming_it(tmp_path, content, message):
    path = tmp_path / 'broken.yaml'
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=message) as caught:
        load_yaml(path)
    assert str(path) in str(caught.value) and '\n' not in str(caught.value)


def test_a_missing_file_names_it(tmp_path):
    with pytest.raises(ConfigError, match='cannot read config file .*nope.yaml'):
        load_yaml(tmp_path / 'nope.yaml')
