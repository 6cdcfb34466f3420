"""Shared cases of the export tests: fits built directly (no solver run), one per model option.

Not a test module of its own (it defines no tests); the export tests import it.
"""

from __future__ import annotations

import numpy as np

import microfit

#: (label, Model options, parameters) -- every model option the exporters must handle.
CASES = {
    "iso-schlick": (dict(), dict(alpha=0.09, f0=[0.95, 0.78, 0.34])),
    "aniso-schlick": (dict(anisotropic=True),
                      dict(alpha_x=0.36, alpha_y=0.0625, rotation=0.52, f0=[0.91, 0.92, 0.92])),
    "aniso-swapped": (dict(anisotropic=True),
                      dict(alpha_x=0.05, alpha_y=0.3, rotation=-0.4, f0=[0.9, 0.9, 0.9])),
    "conductor": (dict(fresnel="conductor"), dict(alpha=0.2, eta=[0.2, 0.9, 1.1],
                                                  k=[3.9, 2.4, 1.9])),
    "plastic": (dict(fresnel="dielectric", diffuse=True),
                dict(alpha=0.15, eta=[1.5, 1.5, 1.5], diffuse_albedo=[0.5, 0.1, 0.05])),
    "plastic-coloured-f0": (dict(diffuse=True, anisotropic=True),
                            dict(alpha_x=0.2, alpha_y=0.1, rotation=0.3, f0=[0.05, 0.04, 0.03],
                                 diffuse_albedo=[0.2, 0.3, 0.6])),
    "beckmann": (dict(ndf="beckmann"), dict(alpha=0.25, f0=[0.6, 0.6, 0.6])),
    "separable": (dict(masking="smith-separable", fresnel="conductor", anisotropic=True),
                  dict(alpha_x=0.3, alpha_y=0.12, rotation=0.8, eta=[1.6, 0.9, 0.6],
                       k=[8.0, 6.0, 5.0])),
    "multiscatter": (dict(multiscatter=True), dict(alpha=0.5, f0=[0.9, 0.6, 0.3])),
}


def make_fit(label, rel_sd=0.01):
    """A :class:`microfit.FitResult` of case ``label`` with a diagonal covariance."""
    options, values = CASES[label]
    model = microfit.Model(**options)
    params = {k: np.asarray(v, float) for k, v in model.params(**values).items()}
    labels, sd = [], []
    for name in model.param_names:
        value = np.atleast_1d(params[name])
        if value.size > 1 or name in ("f0", "eta", "k", "diffuse_albedo"):
            labels += [f"{name}[{i}]" for i in range(value.size)]
        else:
            labels.append(name)
        sd += list(np.maximum(np.abs(value), 0.05) * rel_sd)
    stderr = {}
    i = 0
    for name in model.param_names:
        n = np.atleast_1d(params[name]).size
        stderr[name] = np.asarray(sd[i:i + n]) if params[name].ndim else sd[i]
        i += n
    full = {k: (float(v) if v.ndim == 0 else v) for k, v in params.items()}
    if model.anisotropic:
        full["roughness_x"], full["roughness_y"] = full["alpha_x"] ** 0.5, full["alpha_y"] ** 0.5
    else:
        full["alpha_x"] = full["alpha_y"] = full["alpha"]
        full["roughness"] = full["alpha"] ** 0.5
    return microfit.FitResult(model=model, params=full, stderr=stderr,
                              covariance=np.diag(np.square(sd)), covariance_names=tuple(labels),
                              diagnostics={"converged": True, "message": "built by the test",
                                           "steps": 0, "residual_rms": 0.0, "loss": "log",
                                           "solver": "lm"},
                              data={"path": "none.csv", "sha256": "0" * 64, "n_samples": 1,
                                    "channels": ["r", "g", "b"]})
