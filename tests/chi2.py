"""Chi-square goodness-of-fit harness for direction samplers (spherical histograms).

The sphere of directions is cut into ``n_theta x n_phi`` cells, equal in ``theta`` (over
``[0, pi]``, so directions below the horizon are binned too) and in ``phi``. Samples are
histogrammed; the expected count of each cell is ``N`` times the integral of the claimed
pdf over the cell, by a tensor Gauss-Legendre rule of ``sub x sub`` nodes per cell in
``(theta, phi)`` with the ``sin(theta)`` Jacobian. Cells whose expected count is below
``min_expected`` (5) are pooled into one bin (and dropped if even the pooled bin stays
below it), and Pearson's statistic is compared with the chi-square distribution of
``bins - 1`` degrees of freedom. A test of a family of cases uses the Sidak-corrected level
``1 - (1 - alpha)^(1 / n_cases)`` for each.

This is the test of pbrt-v4 (``src/pbrt/bsdfs_test.cpp``) and Mitsuba 3
(``src/python/python/chi2.py``), written for JAX arrays.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
from scipy.special import chdtrc  # = scipy.stats.chi2.sf(x, k) as chdtrc(k, x), a faster import

from microfit.frames import spherical_to_vector, vector_to_spherical


def sidak(alpha, n_cases):
    """Per-case significance level for ``n_cases`` tests at family-wise level ``alpha``."""
    return 1.0 - (1.0 - alpha) ** (1.0 / n_cases)


@partial(jax.jit, static_argnames=("n_theta", "n_phi"))
def _finite_and_counts(w, n_theta, n_phi):
    """``(all finite, cell counts)`` of ``w``: one program per shape (eagerly, one per
    operation)."""
    theta, phi = vector_to_spherical(w)
    i = jnp.clip(jnp.floor(theta / jnp.pi * n_theta).astype(jnp.int32), 0, n_theta - 1)
    j = jnp.clip(
        jnp.floor((phi + jnp.pi) / (2 * jnp.pi) * n_phi).astype(jnp.int32), 0, n_phi - 1
    )
    return jnp.all(jnp.isfinite(w)), jnp.bincount(i * n_phi + j, length=n_theta * n_phi)


def histogram(w, n_theta=40, n_phi=80):
    """Counts of the unit directions ``w`` (shape ``(N, 3)``) per ``(theta, phi)`` cell."""
    finite, counts = _finite_and_counts(jnp.asarray(w), n_theta, n_phi)
    if not bool(finite):
        raise AssertionError("the sampler returned non-finite directions")
    return np.asarray(counts, dtype=np.float64).reshape(n_theta, n_phi)


#: :func:`microfit.frames.spherical_to_vector` as one program per shape (the quadrature's
#: chunks share one shape).
_to_vector = jax.jit(spherical_to_vector)


#: Number of directions per call of the pdf during the quadrature.
_CHUNK = 1 << 16


def _gauss_rule(sub):
    x, w = np.polynomial.legendre.leggauss(sub)
    return 0.5 * (x + 1.0), 0.5 * w  # on [0, 1]


def _integrate_rects(pdf, rects, sub):
    """Tensor Gauss-Legendre integral of ``pdf * sin(theta)`` over each rectangle.

    ``rects`` is an ``(R, 4)`` array of ``(theta0, theta1, phi0, phi1)``. The pdf is
    evaluated in chunks of one fixed size, so that a jitted ``pdf`` compiles once.
    """
    x, w = _gauss_rule(sub)
    t0, t1, p0, p1 = rects.T
    th = t0[:, None, None] + (t1 - t0)[:, None, None] * x[None, :, None]
    ph = p0[:, None, None] + (p1 - p0)[:, None, None] * x[None, None, :]
    th, ph = np.broadcast_arrays(th, ph)
    flat_t, flat_p = th.reshape(-1), ph.reshape(-1)
    n = flat_t.size
    pad = -n % _CHUNK
    flat_t = np.concatenate([flat_t, np.full(pad, 0.5)])
    flat_p = np.concatenate([flat_p, np.zeros(pad)])
    values = np.concatenate(
        [
            np.asarray(pdf(_to_vector(t, p)))
            for t, p in zip(flat_t.reshape(-1, _CHUNK), flat_p.reshape(-1, _CHUNK))
        ]
    )
    values = values[:n].reshape(th.shape) * np.sin(th)
    weights = w[:, None] * w[None, :]
    area = (t1 - t0) * (p1 - p0)
    return np.einsum("rij,ij->r", values, weights) * area


def cell_probabilities(pdf, n_theta=40, n_phi=80, sub=6, tol=1e-9, max_depth=7):
    """Integral of ``pdf(w)`` (a density over solid angle) over every cell, shape ``(n_theta, n_phi)``.

    Adaptive: a cell (or sub-cell) whose ``sub x sub`` Gauss-Legendre integral differs from
    the sum over its four quarters by more than ``tol`` (a probability) is split, down to
    ``max_depth`` levels. Peaked lobes at grazing angles (much narrower than a cell in
    ``phi``) and the discontinuities of the pdf (where the half vector crosses the horizon)
    are resolved this way.
    """
    dt, dp = np.pi / n_theta, 2 * np.pi / n_phi
    i, j = np.meshgrid(np.arange(n_theta), np.arange(n_phi), indexing="ij")
    i, j = i.reshape(-1), j.reshape(-1)
    rects = np.stack([i * dt, (i + 1) * dt, j * dp - np.pi, (j + 1) * dp - np.pi], axis=-1)
    owner = i * n_phi + j
    whole = _integrate_rects(pdf, rects, sub)
    cells = np.zeros(n_theta * n_phi)
    for depth in range(max_depth + 1):
        t0, t1, p0, p1 = rects.T
        tm, pm = 0.5 * (t0 + t1), 0.5 * (p0 + p1)
        children = np.stack(
            [
                np.stack([t0, tm, p0, pm], -1),
                np.stack([t0, tm, pm, p1], -1),
                np.stack([tm, t1, p0, pm], -1),
                np.stack([tm, t1, pm, p1], -1),
            ],
            axis=1,
        )  # (R, 4, 4)
        parts = _integrate_rects(pdf, children.reshape(-1, 4), sub).reshape(-1, 4)
        refined = parts.sum(axis=1)
        done = (np.abs(refined - whole) <= tol) | (depth == max_depth)
        np.add.at(cells, owner[done], refined[done])
        if done.all():
            break
        rects = children[~done].reshape(-1, 4)
        whole = parts[~done].reshape(-1)
        owner = np.repeat(owner[~done], 4)
    return cells.reshape(n_theta, n_phi)


@dataclass
class Chi2Result:
    """Outcome of one chi-square test."""

    statistic: float
    dof: int
    p_value: float
    level: float
    total_probability: float
    observed: np.ndarray
    expected: np.ndarray

    @property
    def passed(self):
        return self.p_value >= self.level

    def report(self, name=""):
        """A readable summary, with the worst cells (for a failure message)."""
        contrib = (self.observed - self.expected) ** 2 / np.maximum(self.expected, 1e-300)
        contrib = np.where(self.expected >= 5, contrib, 0.0)
        worst = np.argsort(contrib, axis=None)[::-1][:8]
        rows = [
            f"  cell (theta {i}, phi {j}): observed {self.observed[i, j]:.0f}, "
            f"expected {self.expected[i, j]:.1f}"
            for i, j in zip(*np.unravel_index(worst, contrib.shape))
        ]
        return (
            f"{name}: chi2 = {self.statistic:.1f}, dof = {self.dof}, p = {self.p_value:.3g} "
            f"(level {self.level:.3g}), integral of the pdf = {self.total_probability:.6f}\n"
            + "\n".join(rows)
        )


def chi2_test(observed, probabilities, n_samples, level, min_expected=5.0):
    """Pearson's test of cell counts ``observed`` against cell ``probabilities``."""
    expected = np.asarray(probabilities, dtype=np.float64) * n_samples
    observed = np.asarray(observed, dtype=np.float64)
    small = expected < min_expected
    obs_bins = list(observed[~small])
    exp_bins = list(expected[~small])
    pooled_obs, pooled_exp = observed[small].sum(), expected[small].sum()
    if pooled_exp >= min_expected:
        obs_bins.append(pooled_obs)
        exp_bins.append(pooled_exp)
    elif pooled_obs > 4 * min_expected:
        # Many samples where the pdf says there should be (almost) none: reject outright.
        return Chi2Result(np.inf, len(exp_bins) - 1, 0.0, level, probabilities.sum(),
                          observed, expected)
    obs_bins, exp_bins = np.asarray(obs_bins), np.asarray(exp_bins)
    stat = float(np.sum((obs_bins - exp_bins) ** 2 / exp_bins))
    dof = len(exp_bins) - 1
    p_value = float(chdtrc(dof, stat))
    return Chi2Result(stat, dof, p_value, level, float(probabilities.sum()), observed, expected)


def run(sample, pdf, n_samples, key, level, n_theta=40, n_phi=80):
    """Chi-square test of ``sample(u) -> w`` (``u`` of shape ``(N, 2)``) against ``pdf(w)``.

    The quadrature refines until each (sub-)cell is within 0.01 expected samples.
    """
    u = jax.random.uniform(key, (n_samples, 2), dtype=jnp.float64)
    counts = histogram(sample(u), n_theta, n_phi)
    probs = cell_probabilities(pdf, n_theta, n_phi, tol=0.01 / n_samples)
    return chi2_test(counts, probs, n_samples, level)
