"""ISO 8608 road profiles (thesis section 2.2, eq. 2.12, table 2.1).

The displacement PSD of a class is ``G_d(n) = G_d(n0) (n / n0)^-w`` [m^3] with ``n0 = 0.1``
cycles/m and waviness ``w = 2``. A profile is the sum of cosines with amplitudes
``sqrt(2 G_d(n_k) dn)`` and uniformly random phases over the band ``[n_min, n_max]``, built with one
inverse real FFT on the profile's frequency grid ``n_k = k dn``, ``dn = 1 / length``. Its
periodogram is ``G_d(n_k)`` at every bin of the band and its mean-square is ``sum_k G_d(n_k) dn``,
the band integral of ``G_d`` on that grid, without any rescaling. That sum lacks the part of the
band below the lowest bin (the longest wavelengths): with the default 200 m and
``n_min = 0.011`` cycles/m the RMS is 7 % below ``sqrt(integral of G_d from n_min to n_max)``.
Seeded: one seed, one profile.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ebike_abs_controller.config import ConfigError, bounded, config_path, from_mapping, load_yaml
from ebike_abs_controller.jit import njit

PACKAGE = 'ebike_abs_plant'
ROAD_CLASSES = ('A', 'B', 'C', 'D', 'E', 'F')
FLAT = 'flat'


@dataclass(frozen=True)
class RoadSettings:
    """Spectrum and sampling of generated profiles (``config/road.yaml``)."""

    reference_frequency_cpm: float = bounded(0.0, strict_min=True)  # n0, cycles/m
    waviness: float = bounded(0.0, strict_min=True)  # w
    min_frequency_cpm: float = bounded(0.0, strict_min=True)  # n_min, cycles/m
    max_frequency_cpm: float = bounded(0.0, strict_min=True)  # n_max, cycles/m
    spacing_m: float = bounded(0.0, strict_min=True)  # distance between profile samples
    length_m: float = bounded(0.0, strict_min=True)  # profile length


def load_road_config(
    path: str | Path | None = None,
) -> tuple[RoadSettings, dict[str, float]]:
    """Load the settings and the reference PSD per class [m^3] from ``config/road.yaml``."""
    path = Path(path) if path is not None else config_path(PACKAGE, 'road.yaml')
    data = load_yaml(path)
    classes = data.pop('reference_psd_m3', None)
    settings = from_mapping(RoadSettings, data, str(path))
    if not isinstance(classes, dict) or set(classes) != set(ROAD_CLASSES):
        raise ConfigError(f'{path}: reference_psd_m3 must give classes {list(ROAD_CLASSES)}')
    if settings.max_frequency_cpm <= settings.min_frequency_cpm:
        raise ConfigError(f'{path}: max_frequency_cpm must exceed min_frequency_cpm')
    return settings, {name: float(value) for name, value in classes.items()}


def displacement_psd(
    frequency_cpm: np.ndarray, reference_psd_m3: float, settings: RoadSettings
) -> np.ndarray:
    """Eq. 2.12: ``G_d(n) = G_d(n0) (n / n0)^-w``; frequencies (K,) in cycles/m to PSD (K,)."""
    n = np.asarray(frequency_cpm, dtype=float)
    return reference_psd_m3 * (n / settings.reference_frequency_cpm) ** (-settings.waviness)


def generate_profile(
    road_class: str,
    seed: int,
    settings: RoadSettings,
    reference_psd: dict[str, float],
) -> np.ndarray:
    """Road heights z_r [m] of shape (M,), sampled every ``settings.spacing_m`` from x = 0.

    ``road_class`` is ``'flat'`` (all zeros) or one of A-F.
    """
    count = int(round(settings.length_m / settings.spacing_m)) + 1
    if road_class == FLAT:
        return np.zeros(count)
    if road_class not in reference_psd:
        raise ConfigError(
            f'unknown road class {road_class!r}; known: {[FLAT, *sorted(reference_psd)]}'
        )
    # FFT grid: M points spaced dx, frequency resolution dn = 1 / (M dx)
    frequency_step = 1.0 / (count * settings.spacing_m)
    frequencies = np.fft.rfftfreq(count, d=settings.spacing_m)
    in_band = (frequencies >= settings.min_frequency_cpm) & (
        frequencies <= settings.max_frequency_cpm
    )
    amplitudes = np.zeros(frequencies.size)
    amplitudes[in_band] = np.sqrt(
        2.0
        * displacement_psd(frequencies[in_band], reference_psd[road_class], settings)
        * frequency_step
    )
    phases = np.random.default_rng(seed).uniform(0.0, 2.0 * np.pi, frequencies.size)
    # irfft of (M/2) A e^{i phi} gives sum_k A_k cos(2 pi n_k x + phi_k)
    spectrum = 0.5 * count * amplitudes * np.exp(1j * phases)
    return np.fft.irfft(spectrum, n=count)


@njit
def height_at(position_m: float, profile_m: np.ndarray, spacing_m: float) -> float:
    """Road height under the tyre at ``position_m`` by linear interpolation of ``profile_m``.

    Beyond the end of the profile the last height is held.
    """
    scaled = position_m / spacing_m
    if scaled <= 0.0:
        return profile_m[0]
    index = int(scaled)
    if index >= profile_m.size - 1:
        return profile_m[profile_m.size - 1]
    fraction = scaled - index
    return profile_m[index] * (1.0 - fraction) + profile_m[index + 1] * fraction
