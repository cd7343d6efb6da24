"""ISO 8608 road profile core (thesis section 2.2, eq. 2.12, table 2.1)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.signal import periodogram, welch

from ebike_abs_controller.config import ConfigError
from ebike_abs_plant.road import (
    FLAT,
    ROAD_CLASSES,
    RoadSettings,
    displacement_psd,
    generate_profile,
    height_at,
    load_road_config,
)

SEEDS = range(8)


@pytest.fixture(scope='module')
def road() -> tuple[RoadSettings, dict[str, float]]:
    return load_road_config()


def band_integral_m2(reference_psd_m3: float, settings: RoadSettings) -> float:
    """Integral of eq. 2.12 from n_min to n_max (w = 2): G0 n0^2 (1 / n_min - 1 / n_max)."""
    assert settings.waviness == 2.0
    n0 = settings.reference_frequency_cpm
    return (
        reference_psd_m3
        * n0**2
        * (1.0 / settings.min_frequency_cpm - 1.0 / settings.max_frequency_cpm)
    )


def test_reference_psd_doubles_per_class(road):
    settings, psd = road
    assert psd['A'] == pytest.approx(16e-6)
    for lower, upper in zip(ROAD_CLASSES, ROAD_CLASSES[1:], strict=False):
        assert psd[upper] == pytest.approx(4.0 * psd[lower])  # ISO 8608: x4 per class
    assert displacement_psd(np.array([0.1]), psd['A'], settings)[0] == pytest.approx(16e-6)
    assert displacement_psd(np.array([1.0]), psd['A'], settings)[0] == pytest.approx(16e-8)


@pytest.mark.parametrize('road_class', ['A', 'C'])
def test_periodogram_matches_the_class(road, road_class):
    settings, psd = road
    sample_rate = 1.0 / settings.spacing_m
    spectra = []
    for seed in SEEDS:
        profile = generate_profile(road_class, seed, settings, psd)
        frequencies, power = periodogram(
            profile, fs=sample_rate, window='boxcar', detrend=False, scaling='density'
        )
        spectra.append(power)
    mean = np.mean(spectra, axis=0)
    for target in (0.02, 0.1, 0.5, 1.0, 2.0, 5.0, 9.0):
        k = int(np.argmin(np.abs(frequencies - target)))
        expected = displacement_psd(frequencies[k : k + 1], psd[road_class], settings)[0]
        assert mean[k] == pytest.approx(expected, rel=0.01), f'{frequencies[k]:.3f} cycles/m'
    outside = (frequencies > settings.max_frequency_cpm * 1.01) | (
        frequencies < settings.min_frequency_cpm * 0.99
    )
    assert np.all(mean[outside] < 1e-12 * mean.max())


def test_welch_estimate_matches_the_class(road):
    settings, psd = road
    sample_rate = 1.0 / settings.spacing_m
    estimates = [
        welch(generate_profile('B', seed, settings, psd), fs=sample_rate, nperseg=2048)
        for seed in SEEDS
    ]
    frequencies = estimates[0][0]
    mean = np.mean([power for _, power in estimates], axis=0)
    for target in (0.3, 1.0, 3.0, 8.0):
        k = int(np.argmin(np.abs(frequencies - target)))
        expected = displacement_psd(frequencies[k : k + 1], psd['B'], settings)[0]
        assert mean[k] == pytest.approx(expected, rel=0.15), f'{frequencies[k]:.3f} cycles/m'


@pytest.mark.parametrize('road_class', ROAD_CLASSES)
def test_rms_matches_the_integral(road, road_class):
    settings, psd = road
    profile = generate_profile(road_class, 1, settings, psd)
    count = profile.size
    step = 1.0 / (count * settings.spacing_m)
    bins = np.arange(1, count // 2 + 1) * step
    in_band = bins[(bins >= settings.min_frequency_cpm) & (bins <= settings.max_frequency_cpm)]
    grid_integral = float(np.sum(displacement_psd(in_band, psd[road_class], settings)) * step)
    mean_square = float(np.mean(profile**2))
    assert mean_square == pytest.approx(grid_integral, rel=1e-9)  # Parseval on the FFT grid
    # against the continuous band integral only the longest wavelengths are missing
    rms, expected_rms = np.sqrt(mean_square), np.sqrt(band_integral_m2(psd[road_class], settings))
    assert 0.90 * expected_rms < rms <= expected_rms
    assert abs(float(np.mean(profile))) < 1e-12


def test_class_a_rms_is_millimetres(road):
    settings, psd = road
    profile = generate_profile('A', 0, settings, psd)
    assert 0.003 < profile.std() < 0.004  # ISO 8608 class A: a few mm
    assert profile.size == round(settings.length_m / settings.spacing_m) + 1


def test_flat_road_is_zeros(road):
    settings, psd = road
    profile = generate_profile(FLAT, 5, settings, psd)
    assert profile.shape == (round(settings.length_m / settings.spacing_m) + 1,)
    assert np.all(profile == 0.0)


def test_seeded_and_reproducible(road):
    settings, psd = road
    first = generate_profile('C', 42, settings, psd)
    np.testing.assert_array_equal(first, generate_profile('C', 42, settings, psd))
    other = generate_profile('C', 43, settings, psd)
    assert not np.allclose(first, other)
    # same seed, next class: the same shape, twice the height (PSD x4)
    np.testing.assert_allclose(generate_profile('D', 42, settings, psd), 2.0 * first, rtol=1e-12)


def test_unknown_class_names_the_value(road):
    settings, psd = road
    with pytest.raises(ConfigError, match="'G'.*known"):
        generate_profile('G', 0, settings, psd)


def test_height_at_interpolates_and_holds(road):
    settings, psd = road
    profile = generate_profile('B', 3, settings, psd)
    spacing = settings.spacing_m
    assert height_at(5 * spacing, profile, spacing) == pytest.approx(profile[5])
    midway = height_at(5.25 * spacing, profile, spacing)
    assert midway == pytest.approx(0.75 * profile[5] + 0.25 * profile[6])
    assert height_at(-1.0, profile, spacing) == profile[0]
    assert height_at(1e6, profile, spacing) == profile[-1]
