"""Colored noise: unit variance, zero mean, and the 1/f^beta spectrum it promises."""

import numpy as np
import pytest

from interact.planning.noise import colored_noise


@pytest.mark.parametrize("beta", [0.0, 1.0, 2.0, 2.5])
def test_spectrum_slope_matches_beta(beta):
    rng = np.random.default_rng(0)
    x = colored_noise(beta, (2000, 256), rng)
    psd = np.mean(np.abs(np.fft.rfft(x, axis=-1)) ** 2, axis=0)
    f = np.fft.rfftfreq(256)
    band = slice(2, 100)
    slope = np.polyfit(np.log(f[band]), np.log(psd[band]), 1)[0]
    assert slope == pytest.approx(-beta, abs=0.05)


@pytest.mark.parametrize("n", [40, 41])
def test_unit_variance_every_step(n):
    x = colored_noise(2.0, (20000, n), np.random.default_rng(1))
    assert np.allclose(x.std(axis=0), 1.0, atol=0.03)
    assert np.abs(x.mean(axis=0)).max() < 0.05


def test_shape_independent_series_and_seed():
    a = colored_noise(2.0, (3, 4, 2, 40), np.random.default_rng(5))
    b = colored_noise(2.0, (3, 4, 2, 40), np.random.default_rng(5))
    assert a.shape == (3, 4, 2, 40)
    np.testing.assert_array_equal(a, b)
    flat = a.reshape(-1, 40)
    assert not np.allclose(flat[0], flat[1])


def test_brown_noise_is_smoother_than_white():
    rng = np.random.default_rng(2)
    white = colored_noise(0.0, (500, 40), rng)
    brown = colored_noise(2.0, (500, 40), rng)
    assert np.abs(np.diff(brown, axis=-1)).mean() < 0.5 * np.abs(np.diff(white, axis=-1)).mean()
