"""Temporally correlated action noise for training play (`search.colored_noise_scale`).

`actuator_epsilon` redraws bins independently at every move: white noise, whose deviations
last one decision and mostly undo each other. Colored noise with a power spectrum S(f) ~ 1/f^beta
(beta 0 white, 1 pink, 2 red / Brownian-like) keeps a deviation for a stretch of moves, so play
visits states a one-step perturbation does not reach; Eberhard et al., "Pink Noise Is All You
Need" (ICLR 2023), found pink noise a better default than white or Ornstein-Uhlenbeck noise for
off-policy continuous control. Here the noise perturbs a grid action's actuator values in
[-1, 1] units, and each actuator then takes the bin nearest to its perturbed value.
"""

from __future__ import annotations

import numpy as np

from shared.envs import EnvSpec, grid_index


def powerlaw_noise(beta: float, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """float64 array of `shape` whose last axis holds independent sequences of Gaussian noise
    with power spectrum ~ 1/f^beta and unit variance (Timmer & Koenig 1995: random Fourier
    coefficients scaled by f^(-beta/2), inverse FFT). The lowest frequency is 1/n, so over a
    sequence of length n the variance is that of the process, not of its endless drift; the
    division is by the spectrum's exact standard deviation, not the sample's, so each sequence
    keeps its own spread."""
    n = int(shape[-1])
    if n < 1:
        raise ValueError(f"powerlaw_noise: the sequence length must be >= 1 (got {n})")
    if n == 1:
        return rng.standard_normal(shape)
    f = np.fft.rfftfreq(n)
    f[0] = 1.0 / n  # the constant term takes the lowest frequency's scale
    scale = f ** (-beta / 2.0)
    m = f.size
    coef_shape = (*shape[:-1], m)
    re = rng.standard_normal(coef_shape) * scale
    im = rng.standard_normal(coef_shape) * scale
    im[..., 0] = 0.0  # the mean and (n even) the Nyquist term are real
    if n % 2 == 0:
        im[..., -1] = 0.0
    # Var x_t of x = irfft(c): a complex term and its conjugate add 2 Re(c e^(i theta)), of
    # variance 4 scale^2; the real-only constant and Nyquist terms, scale^2
    w = 4.0 * scale ** 2
    w[0] = scale[0] ** 2
    if n % 2 == 0:
        w[-1] = scale[-1] ** 2
    sigma = np.sqrt(w.sum()) / n
    return np.fft.irfft(re + 1j * im, n=n, axis=-1) / sigma


def perturb_grid_action(spec: EnvSpec, action: int, noise: np.ndarray) -> int:
    """The grid action whose bins are nearest to the actuator values of `action` plus `noise`
    (float [act_dim], in [-1, 1] units: each actuator's range mapped to [-1, 1]), clipped to the
    range. Zero noise gives `action` back."""
    bins = spec.action_bins(action).astype(np.float64)
    step = 2.0 / (spec.bins - 1)  # bin spacing in [-1, 1] units
    moved = np.rint(bins + np.asarray(noise, np.float64) / step)
    return grid_index(np.clip(moved, 0, spec.bins - 1).astype(np.int64), spec.bins)
