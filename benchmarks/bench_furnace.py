"""White furnace without compensation: the table of ``benchmarks/results/core_furnace.md``.

A measurement (printed, markdown); the figures quoted in the docs are asserted by
``tests/core/test_model.py::test_furnace_figures_of_the_docs``. Directional albedo
``E(mu_o) = integral of f cos(theta_i) dwi`` of the single-scattering model (F = 1), by the
slope-space quadrature of ``tests/helpers.py`` with 2 x 256 x 256 nodes.

Run from the repository root::

    PYTHONPATH=tests python -m benchmarks.bench_furnace
"""

from __future__ import annotations

import math

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import microfit  # noqa: E402
from helpers import directional_albedo, sph  # noqa: E402


def main():
    lines = ["| ndf | masking | alpha (r = sqrt(alpha)) | mu_o | E(mu_o) | energy lost 1 - E |",
             "|---|---|---|---|---|---|"]
    mus = np.array([0.5, 1.0])
    wos = sph(np.arccos(mus), 0.0)
    for ndf in ("ggx", "beckmann"):
        for masking in ("smith-correlated", "smith-separable"):
            model = microfit.Model(ndf=ndf, masking=masking)
            for alpha in (1.0, 0.25):
                if alpha != 1.0 and masking != "smith-correlated":
                    continue
                albedo = directional_albedo(model, model.params(alpha=alpha, f0=1.0), wos, alpha,
                                            n=256)[:, 0]
                for mu, e in zip(mus, albedo):
                    lines.append(f"| {ndf} | {masking} | {alpha:g} ({math.sqrt(alpha):g}) | "
                                 f"{mu:g} | {e:.4f} | {1 - e:.4f} |")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
