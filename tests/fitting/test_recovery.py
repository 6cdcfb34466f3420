"""Recovery of known parameters over every model option (NDF x masking x Fresnel x diffuse x
multiscatter x iso/aniso).

The full product has 2 x 4 x 3 x 2 x 2 x 2 = 192 configurations (120 valid: multiscatter
needs height-correlated Smith masking). :data:`PAIRWISE` is a covering array of 13 of them in
which every pair of option values that can occur together does (checked by
:func:`test_pairwise_array_covers_every_pair`). Each configuration compiles its own fit
(~10 s on a quiet 2-core machine), so the suite fits :data:`SUITE_ROWS`, 4 rows of the array
in which every value of every option occurs at least once, and
``PYTHONPATH=tests:tests/fitting python -m benchmarks.bench_recovery`` fits all 13.

Tables: 300 monochrome samples, directions uniform in solid angle with cos(theta) >= 0.1,
values from the truth model in float64 (noise-free: a perfect fit exists). Every free
parameter is recovered to :data:`REL_TOL` relative (rotation: absolute, radians).
"""

from __future__ import annotations

import itertools

import pytest

import microfit
from fit_cases import fit_quiet, noise_free_table, recovery_errors

pytestmark = pytest.mark.precision("float64")

OPTIONS = {
    "ndf": ("ggx", "beckmann"),
    "masking": ("smith-correlated", "smith-separable", "schlick-direct", "schlick-ibl"),
    "fresnel": ("schlick", "conductor", "dielectric"),
    "diffuse": (False, True),
    "anisotropic": (False, True),
    "multiscatter": (False, True),
}

#: (masking, fresnel, ndf, diffuse, anisotropic, multiscatter): a pairwise covering array
#: (found by a random search over the 12 masking x fresnel rows plus one).
PAIRWISE = [
    ("smith-correlated", "schlick", "beckmann", True, False, False),
    ("smith-correlated", "conductor", "beckmann", False, False, True),
    ("smith-correlated", "dielectric", "ggx", True, True, True),
    ("smith-separable", "schlick", "beckmann", True, True, False),
    ("smith-separable", "conductor", "ggx", False, True, False),
    ("smith-separable", "dielectric", "ggx", True, False, False),
    ("schlick-direct", "schlick", "ggx", False, True, False),
    ("schlick-direct", "conductor", "beckmann", True, False, False),
    ("schlick-direct", "dielectric", "beckmann", True, True, False),
    ("schlick-ibl", "schlick", "beckmann", False, True, False),
    ("schlick-ibl", "conductor", "ggx", True, True, False),
    ("schlick-ibl", "dielectric", "beckmann", False, False, False),
    ("smith-correlated", "schlick", "ggx", False, True, True),
]
_FIELDS = ("masking", "fresnel", "ndf", "diffuse", "anisotropic", "multiscatter")
CONFIGS = [dict(zip(_FIELDS, row)) for row in PAIRWISE]

#: Rows of :data:`PAIRWISE` fitted in the suite: every value of every option at least once.
SUITE_ROWS = (2, 4, 7, 9)

#: Truth values: roughness (iso / aniso), each Fresnel's colour parameters, the diffuse albedo.
TRUTH_ROUGHNESS = {False: dict(alpha=0.2), True: dict(alpha_x=0.3, alpha_y=0.1, rotation=0.4)}
TRUTH_COLOUR = {"schlick": dict(f0=0.7), "conductor": dict(eta=0.5, k=2.5),
                "dielectric": dict(eta=1.6)}
TRUTH_DIFFUSE = 0.3

#: Noise-free tolerance on every free parameter (relative; rotation absolute).
REL_TOL = 1e-5


def config_id(config):
    return "-".join([config["ndf"], "aniso" if config["anisotropic"] else "iso",
                     config["masking"], config["fresnel"]]
                    + (["diffuse"] if config["diffuse"] else [])
                    + (["ms"] if config["multiscatter"] else []))


def truth_of(config):
    """``(model, truth keywords)`` of one configuration."""
    kw = dict(TRUTH_ROUGHNESS[config["anisotropic"]], **TRUTH_COLOUR[config["fresnel"]])
    if config["diffuse"]:
        kw["diffuse_albedo"] = TRUTH_DIFFUSE
    return microfit.Model(**config), kw


def test_pairwise_array_covers_every_pair():
    """Every pair of values of two options that a valid model can have occurs in a row."""
    rows = [dict(zip(_FIELDS, row)) for row in PAIRWISE]
    for row in rows:
        microfit.Model(**row)  # valid
    missing = []
    for a, b in itertools.combinations(OPTIONS, 2):
        for va, vb in itertools.product(OPTIONS[a], OPTIONS[b]):
            try:
                microfit.Model(**{a: va, b: vb})
            except ValueError:
                continue  # multiscatter with a masking other than smith-correlated
            if not any(r[a] == va and r[b] == vb for r in rows):
                missing.append((a, va, b, vb))
    assert not missing
    suite = [rows[i] for i in SUITE_ROWS]
    for name, values in OPTIONS.items():
        assert {r[name] for r in suite} == set(values), name


@pytest.mark.parametrize("row", SUITE_ROWS, ids=[config_id(CONFIGS[i]) for i in SUITE_ROWS])
def test_noise_free_recovery(row):
    model, truth = truth_of(CONFIGS[row])
    table = noise_free_table(model, truth)
    result, warned = fit_quiet(table, model, starts=1, coarse=None)
    assert result.converged and not warned, result.diagnostics["message"]
    errors = recovery_errors(result, truth)
    assert max(errors.values()) < REL_TOL, errors
