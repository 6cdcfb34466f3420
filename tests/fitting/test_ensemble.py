"""The ensemble run of the posterior (microfit.fitting._ensemble): the run loop, burn-in and
thinning on a target with known moments (every move mixture), and the walker start from the
Laplace approximation. The long runs are ``benchmarks/bench_posterior.py gaussian``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import SimpleNamespace

import numpy as np
import pytest

from microfit.fitting import FitResult, _ensemble
from microfit.params import SPECS
from posterior_cases import MODEL, copper  # noqa: F401 (a fixture)

#: Step cap of the known-Gaussian run.
GAUSSIAN_STEPS = 2500

MEAN = np.array([1.0, -2.0, 0.5])
SD = np.array([0.5, 2.0, 0.01])
CORR = np.array([[1.0, 0.6, 0.0], [0.6, 1.0, -0.4], [0.0, -0.4, 1.0]])
COV = CORR * np.outer(SD, SD)


class GaussianLogProb:
    """A vectorised 3-D Gaussian log-density that counts its calls (emcee's ``log_prob_fn``
    with ``vectorize=True``)."""

    def __init__(self):
        self.prec = np.linalg.inv(COV)
        self.calls = 0

    def __call__(self, theta):
        self.calls += 1
        d = np.asarray(theta) - MEAN
        return -0.5 * np.einsum("ni,ij,nj->n", d, self.prec, d)


@pytest.mark.parametrize("moves", ["de", "laplace-de", "stretch"])
def test_known_gaussian_target_recovers_mean_and_covariance(moves):
    """The run loop, burn-in and thinning on a target with known moments, as emcee's
    integration tests do. The Laplace move gets a deliberately wrong approximation (centre
    off by half a standard deviation, covariance 1.5x too large): Metropolis-Hastings
    corrects for it, the moments stay those of the target."""
    lp = GaussianLogProb()
    rng = np.random.default_rng(3)
    start = lambda: (MEAN + 0.1 * SD * rng.standard_normal((32, 3)), None)  # noqa: E731
    steps = GAUSSIAN_STEPS if moves != "stretch" else 3 * GAUSSIAN_STEPS
    settings = _ensemble.RunSettings(walkers=32, steps=steps, seed=2, progress=False,
                                     chain_path=None, tau_factor=50.0, check_every=100,
                                     save_every=10.0, moves=moves)
    approx = _ensemble.Laplace(MEAN + 0.5 * SD, np.linalg.cholesky(1.5 * COV))
    run = _ensemble.run_ensemble(lp, start, ("a", "b", "c"), settings, {}, approx=approx)
    assert run.converged, run.tau
    if moves != "laplace-de":  # red-blue moves: one call per half ensemble
        assert lp.calls == 1 + 2 * run.n
    flat, burn, thin, warn = _ensemble.reduce_run(run, ("a", "b", "c"), 50.0, None)
    assert not warn and burn >= 2 * np.max(run.tau) - 1 and thin >= 1
    n_eff = run.n * 32 / np.max(run.tau)
    se = SD / math.sqrt(n_eff)
    assert np.all(np.abs(flat.mean(axis=0) - MEAN) < 5 * se)
    np.testing.assert_allclose(flat.std(axis=0), SD, rtol=0.08)
    np.testing.assert_allclose(np.corrcoef(flat.T), CORR, atol=0.08)


@dataclass
class Box:
    """What the walker start reads of a posterior target: the entries and their support."""

    lo: np.ndarray
    hi: np.ndarray
    labels: tuple = ("alpha", "f0[0]", "f0[1]", "f0[2]")
    layout: object = field(default_factory=lambda: SimpleNamespace(
        names=("alpha", "f0"), sizes=(1, 3), size=4))
    nuisance: bool = False
    n_res: int = 0
    ordered: object = None

    @property
    def ndim(self):
        return len(self.labels)

    def inside(self, theta):
        return np.all((theta >= self.lo) & (theta <= self.hi), axis=-1)


def test_walkers_start_from_the_laplace_approximation_inside_the_bounds(copper):  # noqa: F811
    _, _, result = copper
    box = Box(lo=np.array([SPECS["alpha"].lower] + [SPECS["f0"].lower] * 3),
              hi=np.array([SPECS["alpha"].upper] + [SPECS["f0"].upper] * 3))
    flat = lambda theta: np.where(box.inside(theta), 0.0, -np.inf)  # noqa: E731
    rng = np.random.default_rng(0)
    pos, lp = _ensemble.initial_positions(box, result, 400, rng, flat, 1.0)
    assert pos.shape == (400, 4) and np.all(np.isfinite(lp))
    np.testing.assert_allclose(pos.mean(axis=0), np.r_[result.params["alpha"], result.params["f0"]],
                               atol=0, rtol=1e-2)
    sd = np.sqrt(np.diag(result.covariance))
    np.testing.assert_allclose(pos.std(axis=0), sd, rtol=0.15)
    np.testing.assert_allclose(np.corrcoef(pos.T), result.covariance / np.outer(sd, sd),
                               atol=0.15)
    # A parameter on its bound (gold's red F0 = 1; no Laplace variance there): the walkers
    # start inside the bounds all the same.
    held = np.zeros((4, 4), bool)
    held[1, :] = held[:, 1] = True
    on_bound = FitResult(
        model=MODEL, params=dict(result.params, f0=np.r_[1.0, result.params["f0"][1:]]),
        stderr=result.stderr, covariance=np.where(held, np.nan, result.covariance),
        covariance_names=result.covariance_names, diagnostics=result.diagnostics,
        data=result.data)
    pos, lp = _ensemble.initial_positions(box, on_bound, 64, rng, flat, 1.0)
    assert np.all(pos[:, 1] <= 1.0) and np.all(box.inside(pos)) and np.all(np.isfinite(lp))
