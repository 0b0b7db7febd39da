"""Coloured exploration noise for the acting policy (``sac.noise_beta``; beyond the paper).

SAC explores with white noise: a = tanh(mu + sigma * eps_t), eps_t drawn afresh every step. At the
small temperature a BC-initialised policy settles at (sigma ~0.1), white noise averages out within a
few steps, so the hand never strays far from the demo's path: on Button-Press the BC policy from one
demo presses buttons left of centre and misses those to the right, and a run whose actor never
brings its hand near them has no segment there for a label to prefer. Coloured noise (Eberhard et
al. 2023, "Pink noise is all you need") keeps the same per-step marginal N(0, 1) but correlates it
over time, with power spectrum ~ 1 / f^beta: beta = 0 is white, 1 pink, 2 red (Brownian-like), so
the perturbation drifts for many steps and moves the whole trajectory. Only acting changes: the
replay stores the actions taken, and SAC's losses still sample white noise (off-policy).

One sequence per episode, drawn at its start from the caller's generator: a run's noise repeats
with its seed, and a checkpoint (always between episodes) needs only the generator's state.
"""

from __future__ import annotations

import numpy as np


def colored_noise(beta: float, steps: int, dims: int, rng: np.random.Generator) -> np.ndarray:
    """(steps, dims) Gaussian noise, each column with power spectrum ~ f^-beta and unit variance.

    Drawn in the frequency domain: each rfft bin k gets a complex Gaussian scaled by f_k^(-beta/2)
    (the zero bin takes the lowest non-zero frequency's scale, so the mean drifts like the slowest
    wave instead of dominating), then one inverse FFT. The result is divided by its theoretical
    standard deviation, so every step's marginal is N(0, 1) whatever beta is."""
    if steps < 2:
        return rng.standard_normal((steps, dims)).astype(np.float32)  # no spectrum to shape
    f = np.fft.rfftfreq(steps)
    f[0] = f[1]
    scale = f ** (-beta / 2.0)
    re = rng.standard_normal((dims, len(f))) * scale
    im = rng.standard_normal((dims, len(f))) * scale
    im[:, 0] = 0.0  # the zero bin is real
    if steps % 2 == 0:
        im[:, -1] = 0.0  # and so is the Nyquist bin of an even length
    x = np.fft.irfft(re + 1j * im, n=steps, axis=-1)
    # Var x_t = (sum over bins of w_k s_k^2) / n^2: irfft adds each complex bin twice (it and its
    # mirror image), so w = 4 for those and 1 for the real-only ones.
    w = np.full(len(f), 4.0)
    w[0] = 1.0
    if steps % 2 == 0:
        w[-1] = 1.0
    sigma = np.sqrt(np.sum(w * scale ** 2)) / steps
    return (x / sigma).T.astype(np.float32)


class EpisodeNoise:
    """The noise one env's actions take, one episode at a time: ``start`` draws the episode's
    sequence, ``next`` hands out its rows in order (white noise past its end)."""

    def __init__(self, beta: float, act_dim: int, steps: int, rng: np.random.Generator):
        self.beta, self.act_dim, self.steps, self.rng = beta, act_dim, steps, rng
        self.seq = np.zeros((0, act_dim), np.float32)
        self.t = 0

    def start(self) -> None:
        self.seq, self.t = colored_noise(self.beta, self.steps, self.act_dim, self.rng), 0

    def next(self) -> np.ndarray:
        row = self.seq[self.t] if self.t < len(self.seq) else self.rng.standard_normal(self.act_dim, np.float32)
        self.t += 1
        return row
