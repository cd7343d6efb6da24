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


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, with a clear error for a missing or malformed file."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise ConfigError(f'cannot read config file {path}: {error.strerror}') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as error:
        raise ConfigError(f'config file {path} is not valid YAML: {error}') from None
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
