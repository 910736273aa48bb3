"""Gaussian noise with a power-law spectrum, PSD(f) ∝ 1 / f^beta (iCEM's colored noise).

Algorithm of Timmer & König (1995), as in the ``colorednoise`` package (REFERENCE §5.2): draw
Gaussian real and imaginary Fourier coefficients, scale them by ``f^(-beta/2)``, make the DC and
Nyquist bins real (with the sqrt(2) correction that keeps their variance right), inverse real FFT,
and divide by the theoretical standard deviation so every sample is marginally N(0, 1).
The ensemble variance is exactly 1 at every step (the DC bin is part of the normaliser).
beta = 0 is white noise, 1 pink, 2 brown (the paper's choice: smooth control sequences).
"""

from __future__ import annotations

import numpy as np


def colored_noise(
    beta: float, shape: tuple[int, ...], rng: np.random.Generator, fmin: float = 0.0
) -> np.ndarray:
    """Unit-variance, zero-mean power-law noise of ``shape``; the LAST axis is time, all other
    axes are independent series. ``fmin`` (0 <= fmin <= 0.5, in cycles per sample) flattens the
    spectrum below it; it is raised to at least 1/n so the DC bin stays finite."""
    n = shape[-1]
    f = np.fft.rfftfreq(n)
    fmin = max(fmin, 1.0 / n)
    cutoff = int(np.sum(f < fmin))
    if 0 < cutoff < len(f):
        f[:cutoff] = f[cutoff]
    scale = f ** (-beta / 2.0)
    # Exact std of the inverse transform: the real DC (and, for even n, Nyquist) bins carry
    # variance 2 s^2, every other bin 4 s^2 (its conjugate twin included), all over n^2. Unlike
    # the ``colorednoise`` package we include DC, so the output has exactly unit variance.
    var = 4.0 * scale**2
    var[0] = 2.0 * scale[0] ** 2
    if n % 2 == 0:
        var[-1] = 2.0 * scale[-1] ** 2
    sigma = np.sqrt(np.sum(var)) / n
    coeff_shape = tuple(shape[:-1]) + (len(f),)
    real = rng.standard_normal(coeff_shape) * scale
    imag = rng.standard_normal(coeff_shape) * scale
    if n % 2 == 0:
        imag[..., -1] = 0.0
        real[..., -1] *= np.sqrt(2.0)
    imag[..., 0] = 0.0
    real[..., 0] *= np.sqrt(2.0)
    return np.fft.irfft(real + 1j * imag, n=n, axis=-1) / sigma
