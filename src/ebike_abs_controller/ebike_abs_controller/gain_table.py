"""Per-surface CBM gain table (thesis table 3.4); range checks of the controller's settings.

File format of ``config/cbm_gains.yaml`` (the thesis's values: ``config/cbm_gains_thesis.yaml``)::

    surfaces:
      wet:
        k1_mps2: 16.38          # P1 threshold -omega_dot R > k1
        k3_mps2: 16.38          # R3 threshold  omega_dot R > k3
        release_delay_s: 0.001  # R2 fixed delay (the thesis's kappa_2)
        source: thesis table 3.4     # optional metadata
        seed: 0                      # optional: GA seed
        fitness: 4.22                # optional: GA fitness (e.g. braking distance, m)

The GA tuner writes the same format with :func:`save_gain_table`. A surface is selected by name;
an unknown name is a :class:`ebike_abs_controller.config.ConfigError` that lists the known ones.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import yaml

from ebike_abs_controller.config import ConfigError, bounded, config_path, from_mapping, load_yaml

PACKAGE = 'ebike_abs_controller'
DEFAULT_GAIN_TABLE = 'cbm_gains.yaml'
THESIS_GAIN_TABLE = 'cbm_gains_thesis.yaml'


def check_fields(instance: object, source: str) -> None:
    """Check the numeric fields of dataclass ``instance`` against their ``bounded`` metadata.

    The same checks :func:`ebike_abs_controller.config.from_mapping` applies to file values, for
    dataclasses built directly in code. Raises :class:`ConfigError` naming ``source``, the field
    and the bad value.
    """
    for field in dataclasses.fields(instance):
        metadata = field.metadata
        if 'minimum' not in metadata:
            continue
        value = getattr(instance, field.name)
        where = f'{source}.{field.name}'
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f'{where}: expected a number, got {value!r}')
        if not math.isfinite(value):
            raise ConfigError(f'{where}: expected a finite number, got {value!r}')
        if field.type in (int, 'int') and not float(value).is_integer():
            raise ConfigError(f'{where}: expected a whole number, got {value!r}')
        minimum, maximum = metadata['minimum'], metadata['maximum']
        if minimum is not None and metadata['strict_min'] and not value > minimum:
            raise ConfigError(f'{where}: {value!r} must be greater than {minimum}')
        if minimum is not None and value < minimum:
            raise ConfigError(f'{where}: {value!r} must be at least {minimum}')
        if maximum is not None and value > maximum:
            raise ConfigError(f'{where}: {value!r} must be at most {maximum}')


@dataclass(frozen=True)
class SurfaceGains:
    """CBM gains of one surface (table 3.4) with optional provenance.

    Attributes
    ----------
    k1_mps2 : float
        P1 wheel-deceleration threshold [m/s^2].
    k3_mps2 : float
        R3 wheel-acceleration threshold [m/s^2].
    release_delay_s : float
        R2 fixed delay after a release starts [s].
    source : str
        Where the values come from (e.g. 'thesis table 3.4', 'GA').
    seed : int or None
        Seed of the GA run that produced them.
    fitness : float or None
        Fitness of the GA's best candidate (smaller is better).
    """

    k1_mps2: float = bounded(0.0, 1000.0, strict_min=True)
    k3_mps2: float = bounded(-1000.0, 1000.0)
    release_delay_s: float = bounded(0.0, 10.0)
    source: str = ''
    seed: int | None = None
    fitness: float | None = None

    def __post_init__(self) -> None:
        check_fields(self, 'gains')
        if self.seed is not None and (
            isinstance(self.seed, bool) or not isinstance(self.seed, int)
        ):
            raise ConfigError(f'gains.seed: expected a whole number or null, got {self.seed!r}')
        if self.fitness is not None and (
            isinstance(self.fitness, bool)
            or not isinstance(self.fitness, (int, float))
            or math.isnan(self.fitness)
        ):
            raise ConfigError(f'gains.fitness: expected a number or null, got {self.fitness!r}')

    def as_mapping(self) -> dict[str, object]:
        """The YAML mapping of this entry (metadata left out when unset)."""
        entry: dict[str, object] = {
            'k1_mps2': float(self.k1_mps2),
            'k3_mps2': float(self.k3_mps2),
            'release_delay_s': float(self.release_delay_s),
        }
        if self.source:
            entry['source'] = self.source
        if self.seed is not None:
            entry['seed'] = int(self.seed)
        if self.fitness is not None:
            entry['fitness'] = float(self.fitness)
        return entry


def gain_table_path(filename: str = DEFAULT_GAIN_TABLE) -> Path:
    """Path of an installed gain table (default ``config/cbm_gains.yaml``)."""
    return config_path(PACKAGE, filename)


def load_gain_table(path: str | Path | None = None) -> dict[str, SurfaceGains]:
    """Load a gain table: surface name -> :class:`SurfaceGains` (default: ``cbm_gains.yaml``)."""
    path = Path(path) if path is not None else gain_table_path()
    data = load_yaml(path)
    unknown = sorted(set(data) - {'surfaces'})
    if unknown:
        raise ConfigError(f'{path}: unknown top-level key(s) {unknown}; expected ["surfaces"]')
    surfaces = data.get('surfaces')
    if not isinstance(surfaces, dict) or not surfaces:
        raise ConfigError(f'{path}: expected a non-empty mapping "surfaces"')
    return {
        str(name): from_mapping(SurfaceGains, entry, f'{path}:surfaces.{name}')
        for name, entry in surfaces.items()
    }


def gains_for_surface(surface: str, table: dict[str, SurfaceGains]) -> SurfaceGains:
    """Gains of ``surface``, with an error naming the known surfaces otherwise."""
    try:
        return table[surface]
    except KeyError:
        raise ConfigError(
            f'unknown surface {surface!r} in the CBM gain table; known: {sorted(table)}'
        ) from None


def save_gain_table(path: str | Path, table: dict[str, SurfaceGains], header: str = '') -> None:
    """Write ``table`` in the format :func:`load_gain_table` reads.

    ``header`` (may span lines) is written as YAML comments above the table.
    """
    if not table:
        raise ConfigError(f'{path}: refusing to write an empty gain table')
    comments = ''.join(f'# {line}\n'.replace('# \n', '#\n') for line in header.splitlines())
    body = yaml.safe_dump(
        {'surfaces': {name: gains.as_mapping() for name, gains in table.items()}},
        sort_keys=False,
        default_flow_style=False,
    )
    Path(path).write_text(comments + body)
