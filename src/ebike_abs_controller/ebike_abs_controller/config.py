"""Typed loading of the workspace's YAML configuration (``config/*.yaml``).

Every model parameter has one home, a YAML file in the workspace's ``config/`` directory, installed
into ``share/<package>/config``. This module finds those files and turns their mappings into frozen
dataclasses, refusing missing, unknown, non-numeric or out-of-range values with a
:class:`ConfigError` that names the file, the key and the bad value.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import yaml

T = TypeVar('T')

CONFIG_DIR_ENV = 'EBIKE_ABS_CONFIG_DIR'


class ConfigError(ValueError):
    """A configuration file or value is missing or invalid."""


def bounded(
    minimum: float | None = None, maximum: float | None = None, *, strict_min: bool = False
) -> Any:
    """Dataclass field with a numeric range, checked by :func:`check_ranges`.

    ``strict_min``: the value must be greater than ``minimum`` rather than at least ``minimum``.
    """
    return dataclasses.field(
        metadata={'minimum': minimum, 'maximum': maximum, 'strict_min': strict_min}
    )


def config_dir(package: str) -> Path:
    """Directory holding ``package``'s configuration files.

    Order: ``$EBIKE_ABS_CONFIG_DIR``; the installed ``share/<package>/config`` (ament index);
    the source tree's ``config/`` (running from a checkout without a build).
    """
    override = os.environ.get(CONFIG_DIR_ENV)
    if override:
        return Path(override)
    try:
        from ament_index_python.packages import (
            PackageNotFoundError,
            get_package_share_directory,
        )

        try:
            return Path(get_package_share_directory(package)) / 'config'
        except (PackageNotFoundError, OSError):  # not installed, or no ament index at all
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parents[3] / 'config'


def config_path(package: str, filename: str) -> Path:
    """Path of ``filename`` among ``package``'s configuration files."""
    return config_dir(package) / filename


#: YAML 1.2 floats that YAML 1.1 (PyYAML) reads as strings: an exponent without a dot in the
#: mantissa or without a sign (1e30, 1.0e30, 2.5E-3 already is a float in both).
_EXPONENT_FLOAT = re.compile(r'^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$')


class ConfigLoader(getattr(yaml, 'CSafeLoader', yaml.SafeLoader)):
    """A safe loader that refuses duplicate keys and reads 1e30-style numbers as floats.

    libyaml's parser (``CSafeLoader``) where PyYAML has it: a node reads its eight config files
    in a tenth of the time. The pure-Python ``SafeLoader`` otherwise.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        """Build a mapping; a key given twice is a ``ConstructorError`` at the second one."""
        seen: dict[Any, yaml.Mark] = {}
        for key_node, _ in node.value:
            if key_node.tag == 'tag:yaml.org,2002:merge':
                continue
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node.start_mark)
            except TypeError:  # an unhashable key: construct_mapping names it
                continue
            if first is not key_node.start_mark:
                raise yaml.constructor.ConstructorError(
                    None,
                    None,
                    f'duplicate key {key!r} (first given on line {first.line + 1}); '
                    'give each key once',
                    key_node.start_mark,
                )
        return super().construct_mapping(node, deep=deep)


ConfigLoader.add_implicit_resolver(
    'tag:yaml.org,2002:float', _EXPONENT_FLOAT, list('-+0123456789.')
)


def parse_yaml(text: str, source: str) -> Any:
    """Parse ``text`` with :class:`ConfigLoader`; a ConfigError names ``source`` and the line."""
    try:
        return yaml.load(text, Loader=ConfigLoader)  # a SafeLoader: no arbitrary objects
    except yaml.MarkedYAMLError as error:
        mark = error.problem_mark or error.context_mark
        where = f' (line {mark.line + 1}, column {mark.column + 1})' if mark is not None else ''
        problem = error.problem or error.context or 'malformed YAML'
        raise ConfigError(f'{source} is not valid YAML: {problem}{where}') from None
    except yaml.YAMLError as error:
        raise ConfigError(f'{source} is not valid YAML: {error}') from None


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, with a clear one-line error for a missing or malformed file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f'cannot read config file {path}: {error.strerror}') from None
    except UnicodeDecodeError:
        raise ConfigError(f'config file {path} is not a text (UTF-8) file') from None
    data = parse_yaml(text, f'config file {path}')
    if not isinstance(data, dict):
        raise ConfigError(f'config file {path} must hold a mapping, not {type(data).__name__}')
    return data


def from_mapping(cls: type[T], mapping: Mapping[str, Any], source: str) -> T:
    """Build dataclass ``cls`` from ``mapping``, checking keys, types and ranges.

    ``source`` names where the mapping came from (file and section) for error messages.
    Nested dataclass fields are built recursively from nested mappings.
    """
    if not isinstance(mapping, Mapping):
        raise ConfigError(f'{source}: expected a mapping, got {mapping!r}')
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(mapping) - set(fields))
    if unknown:
        raise ConfigError(f'{source}: unknown key(s) {unknown}; expected {sorted(fields)}')
    values: dict[str, Any] = {}
    hints = _resolved_types(cls)
    for name, field in fields.items():
        if name not in mapping:
            if field.default is not dataclasses.MISSING:
                continue
            raise ConfigError(f'{source}: missing key {name!r}')
        values[name] = _convert(hints[name], mapping[name], f'{source}.{name}')
    try:
        instance = cls(**values)
    except ConfigError as error:
        raise ConfigError(f'{source}: {error}') from None
    check_ranges(instance, f'{source}.')
    return instance


def check_ranges(instance: Any, prefix: str = '') -> None:
    """Check every field declared with :func:`bounded` against its range."""
    for field in dataclasses.fields(instance):
        if 'minimum' in field.metadata:
            _check_range(getattr(instance, field.name), prefix + field.name, field.metadata)


def _resolved_types(cls: type) -> dict[str, Any]:
    import typing

    return typing.get_type_hints(cls)


def _convert(kind: Any, value: Any, where: str) -> Any:
    if dataclasses.is_dataclass(kind):
        return from_mapping(kind, value, where)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f'{where}: expected true/false, got {value!r}')
        return value
    if kind in (float, int):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{where}: expected a number, got {value!r}')
        if kind is int and not float(value).is_integer():
            raise ConfigError(f'{where}: expected a whole number, got {value!r}')
        number = kind(value)
        if not math.isfinite(number):
            raise ConfigError(f'{where}: expected a finite number, got {value!r}')
        return number
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f'{where}: expected a string, got {value!r}')
        return value
    return value


def _check_range(number: float, where: str, metadata: Mapping[str, Any]) -> None:
    if not isinstance(number, (int, float)) or not math.isfinite(number):
        raise ConfigError(f'{where}: expected a finite number, got {number!r}')
    minimum, maximum = metadata.get('minimum'), metadata.get('maximum')
    if minimum is not None:
        if metadata.get('strict_min') and not number > minimum:
            raise ConfigError(f'{where}: {number!r} must be greater than {minimum}')
        if number < minimum:
            raise ConfigError(f'{where}: {number!r} must be at least {minimum}')
    if maximum is not None and number > maximum:
        raise ConfigError(f'{where}: {number!r} must be at most {maximum}')
