"""What a user writes instead of microfit: numpy + scipy ``least_squares``, 3 starts.

GGX with height-correlated Smith masking and Schlick F0 (microfit's default model), the log
loss with microfit's log floor (1e-6 x each channel's peak), bounds as microfit's. Usage:
``python scipy_script.py TABLE.csv [TABLE.csv ...] [--anisotropic]``; prints one JSON line
of parameters per table. The reference of ``bench_latency.py`` (process wall time).
"""
import json
import sys

import numpy as np
from scipy.optimize import least_squares


def read(path):
    lines = open(path).read().splitlines()
    deg = any(line.startswith("# units: deg") for line in lines)
    start = next(i for i, line in enumerate(lines) if not line.startswith("#"))
    cols = lines[start].split(",")
    data = np.loadtxt(lines[start + 1:], delimiter=",", ndmin=2)
    ang = data[:, [cols.index(c) for c in ("theta_i", "phi_i", "theta_o", "phi_o")]]
    ang = np.radians(ang) if deg else ang
    vec = lambda t, p: np.stack([np.sin(t) * np.cos(p), np.sin(t) * np.sin(p), np.cos(t)], 1)
    return vec(ang[:, 0], ang[:, 1]), vec(ang[:, 2], ang[:, 3]), data[:, [cols.index(c) for c in "rgb"]]


def brdf(x, wi, wo, aniso):
    ax, ay, rot, f0 = (x[0], x[1], x[2], x[3:]) if aniso else (x[0], x[0], 0.0, x[1:])
    c, s = np.cos(rot), np.sin(rot)
    loc = lambda w: (c * w[:, 0] + s * w[:, 1], -s * w[:, 0] + c * w[:, 1], w[:, 2])
    h = wi + wo
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    hx, hy, hz = loc(h)
    d = 1.0 / (np.pi * ax * ay * ((hx / ax) ** 2 + (hy / ay) ** 2 + hz ** 2) ** 2)
    lam = lambda w: (np.sqrt(1 + ((ax * w[0]) ** 2 + (ay * w[1]) ** 2) / w[2] ** 2) - 1) / 2
    g = 1.0 / (1.0 + lam(loc(wi)) + lam(loc(wo)))
    f = f0 + (1 - f0) * (1 - np.sum(wi * h, 1, keepdims=True)) ** 5
    return (d * g / (4 * wi[:, 2] * wo[:, 2]))[:, None] * f


def fit(wi, wo, y, aniso):
    eps = 1e-6 * y.max(0)
    res = lambda x: (np.log(brdf(x, wi, wo, aniso) + eps) - np.log(y + eps)).ravel()
    lo = [1e-4, 1e-4, -np.pi / 2] * aniso or [1e-4]
    hi = [1.0, 1.0, np.pi / 2] * aniso or [1.0]
    best = None
    for a in (0.02, 0.1, 0.4):  # three starts
        x0 = ([a * 2, a / 2, 0.0] if aniso else [a]) + [0.5] * 3
        sol = least_squares(res, x0, bounds=(lo + [0.0] * 3, hi + [1.0] * 3), method="trf")
        best = sol if best is None or sol.cost < best.cost else best
    return best.x


if __name__ == "__main__":
    aniso = "--anisotropic" in sys.argv
    for path in (a for a in sys.argv[1:] if not a.startswith("--")):
        x = fit(*read(path), aniso)
        print(json.dumps({"path": path, "x": x.tolist()}))
