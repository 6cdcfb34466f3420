"""The microfacet BRDF: a static, hashable configuration plus a parameter pytree.

``f(wi, wo) = F(wi.h) D(h) G(wi, wo) / (4 cos(theta_i) cos(theta_o)) [+ rho_d / pi]``
(Cook & Torrance 1982; Walter et al. 2007, eq. 20), in 1/sr, not multiplied by cos(theta).

References
----------
R. L. Cook, K. E. Torrance, "A Reflectance Model for Computer Graphics", ACM TOG 1(1), 1982.
B. Walter et al., "Microfacet Models for Refraction through Rough Surfaces", EGSR 2007.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import energy as _energy
from . import fresnel as _fresnel
from . import masking as _masking
from . import ndf as _ndf
from . import roughness as _roughness
from . import sampling as _sampling
from ._numerics import clamp_alpha, clamp_cos
from .frames import components, rotate_z
from .params import SPECS

__all__ = ["Geometry", "Model", "geometry"]

_INV_PI = 1.0 / math.pi


def _choice(name, value, valid):
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid: {', '.join(map(repr, valid))}")


@dataclass(frozen=True)
class Model:
    """A microfacet BRDF configuration. Hashable and static: it is never traced.

    Parameters
    ----------
    ndf : {"ggx", "beckmann"}
        Normal distribution (:mod:`microfit.ndf`).
    anisotropic : bool
        Separate ``alpha_x``, ``alpha_y`` and a tangent ``rotation``; otherwise one ``alpha``
        and no anisotropic terms in the compiled code.
    masking : {"smith-correlated", "smith-separable", "schlick-direct", "schlick-ibl"}
        Masking-shadowing (:mod:`microfit.masking`). The Schlick-k variants use the
        perceptual roughness of ``roughness_convention`` (of ``sqrt(alpha_x alpha_y)`` when
        anisotropic).
    fresnel : {"schlick", "conductor", "dielectric"}
        Fresnel term (:mod:`microfit.fresnel`); parameters ``f0`` (and optional ``f90``),
        ``eta`` and ``k``, or ``eta``.
    diffuse : bool
        Add a Lambertian lobe ``diffuse_albedo / pi``.
    multiscatter : bool
        Add the Kulla-Conty (2017) multiple-scattering compensation lobe
        ``f_ms F_ms`` (:mod:`microfit.energy`), so that a white surface conserves energy.
        Needs ``masking="smith-correlated"`` (the albedo table is computed for it). An
        anisotropic model uses the isotropic table at ``alpha = sqrt(alpha_x alpha_y)``
        (an approximation: the compensation then depends on the elevations only, not on
        the azimuths; its furnace error, measured, is in benchmarks/results/energy.md).
    roughness_convention : {"squared", "linear"}
        How perceptual roughness maps to alpha at the edges (``alpha = r^2`` or ``r``).

    Examples
    --------
    >>> import jax.numpy as jnp, microfit
    >>> model = microfit.Model(ndf="ggx")
    >>> params = model.params(roughness=0.5, f0=[0.95, 0.64, 0.54])
    >>> w = jnp.array([[0.0, 0.0, 1.0]])
    >>> model.eval(params, w, w).shape
    (1, 3)
    """

    ndf: str = "ggx"
    anisotropic: bool = False
    masking: str = "smith-correlated"
    fresnel: str = "schlick"
    diffuse: bool = False
    multiscatter: bool = False
    roughness_convention: str = "squared"

    def __post_init__(self):
        _choice("ndf", self.ndf, _ndf.NDFS)
        _choice("masking", self.masking, _masking.MASKINGS)
        _choice("fresnel", self.fresnel, _fresnel.FRESNELS)
        _choice("roughness_convention", self.roughness_convention, _roughness.CONVENTIONS)
        for flag in ("anisotropic", "diffuse", "multiscatter"):
            if not isinstance(getattr(self, flag), (bool, np.bool_)):
                raise ValueError(f"{flag} must be True or False, got {getattr(self, flag)!r}")
        if self.multiscatter and self.masking != "smith-correlated":
            raise ValueError(
                "multiscatter=True needs masking='smith-correlated' (the albedo table of "
                f"microfit.energy is computed for it), got masking={self.masking!r}"
            )

    # ------------------------------------------------------------------ parameters
    @property
    def param_names(self) -> tuple[str, ...]:
        """The required parameter names of this configuration, in a fixed order."""
        names = ["alpha_x", "alpha_y", "rotation"] if self.anisotropic else ["alpha"]
        names += {"schlick": ["f0"], "conductor": ["eta", "k"], "dielectric": ["eta"]}[
            self.fresnel
        ]
        if self.diffuse:
            names.append("diffuse_albedo")
        return tuple(names)

    @property
    def optional_param_names(self) -> tuple[str, ...]:
        """Parameters the configuration accepts but does not require (``f90`` for Schlick)."""
        return ("f90",) if self.fresnel == "schlick" else ()

    def params(
        self,
        *,
        alpha=None,
        alpha_x=None,
        alpha_y=None,
        roughness=None,
        roughness_x=None,
        roughness_y=None,
        rotation=None,
        f0=None,
        f90=None,
        eta=None,
        k=None,
        diffuse_albedo=None,
        dtype=None,
    ) -> dict:
        """Build the parameter pytree of this configuration.

        Roughness is given either as ``alpha`` (``alpha_x``, ``alpha_y``) or as perceptual
        ``roughness`` (``roughness_x``, ``roughness_y``) under ``roughness_convention``, never
        both. An anisotropic model given one ``alpha`` is isotropic in value. Colours
        (``f0``, ``f90``, ``eta``, ``k``, ``diffuse_albedo``) are scalars (monochrome) or one
        value per channel. ``dtype`` defaults to JAX's default float.

        Raises ``ValueError`` for missing, contradictory, unused or out-of-range values.
        """
        conv = self.roughness_convention
        given = {
            "alpha": alpha,
            "alpha_x": alpha_x,
            "alpha_y": alpha_y,
            "roughness": roughness,
            "roughness_x": roughness_x,
            "roughness_y": roughness_y,
        }
        given = {key: val for key, val in given.items() if val is not None}
        uses_alpha = any(key.startswith("alpha") for key in given)
        uses_rough = any(key.startswith("roughness") for key in given)
        if uses_alpha and uses_rough:
            raise ValueError(
                "give roughness either as alpha or as perceptual roughness, not both "
                f"(got {', '.join(sorted(given))})"
            )
        if not given:
            raise ValueError("missing roughness: give alpha=... (or roughness=..., perceptual)")
        to_alpha = (lambda v: _roughness.roughness_to_alpha(v, conv)) if uses_rough else (
            lambda v: v
        )
        prefix = "roughness" if uses_rough else "alpha"
        single = given.get(prefix)
        ax = given.get(prefix + "_x")
        ay = given.get(prefix + "_y")
        if single is not None and (ax is not None or ay is not None):
            raise ValueError(f"give {prefix}=... or {prefix}_x/{prefix}_y=..., not both")
        if single is None and (ax is None or ay is None):
            raise ValueError(f"give both {prefix}_x and {prefix}_y")

        out = {}
        if self.anisotropic:
            if single is not None:
                ax = ay = single
            out["alpha_x"] = to_alpha(ax)
            out["alpha_y"] = to_alpha(ay)
            out["rotation"] = 0.0 if rotation is None else rotation
        else:
            if single is None:
                if not np.array_equal(np.asarray(ax), np.asarray(ay)):
                    raise ValueError(
                        f"{prefix}_x != {prefix}_y for an isotropic model; "
                        "use Model(anisotropic=True)"
                    )
                single = ax
            if rotation is not None:
                raise ValueError("rotation is a parameter of anisotropic models only")
            out["alpha"] = to_alpha(single)

        colours = {"f0": f0, "f90": f90, "eta": eta, "k": k, "diffuse_albedo": diffuse_albedo}
        allowed = set(self.param_names) | set(self.optional_param_names)
        for name, value in colours.items():
            if value is None:
                continue
            if name not in allowed:
                raise ValueError(
                    f"{name} is not a parameter of {self!r}; its parameters: "
                    + ", ".join(self.param_names + self.optional_param_names)
                )
            out[name] = value
        missing = [name for name in self.param_names if name not in out]
        if missing:
            raise ValueError(f"missing parameter(s) {', '.join(missing)} for {self!r}")

        dtype = jnp.zeros(()).dtype if dtype is None else dtype
        result = {}
        for name, value in out.items():
            arr = jnp.asarray(value, dtype=dtype)
            if SPECS[name].colour:
                arr = jnp.atleast_1d(arr)
                if arr.ndim != 1:
                    raise ValueError(f"{name} must be a scalar or 1-d (one value per channel)")
            elif arr.ndim != 0:
                raise ValueError(f"{name} must be a scalar, got shape {arr.shape}")
            _check_range(name, arr)
            result[name] = arr
        self._channels(result)  # colours of 1 or C channels, never two different C
        return result

    # ------------------------------------------------------------------ evaluation
    def eval(self, params, wi, wo):
        """BRDF values ``f(wi, wo)`` in 1/sr, shape ``(..., C)``.

        ``wi`` (towards the light) and ``wo`` (towards the viewer) are unit vectors of shape
        ``(..., 3)`` in the local frame; ``C`` is the broadcast channel count of the colour
        parameters. Zero where either direction is at or below the horizon. Jitted (the
        configuration is static); composes with ``jax.jit``, ``jax.vmap`` and ``jax.grad``.
        """
        return _eval_jit(self, params, wi, wo)

    # ------------------------------------------------------------------ sampling
    def sample(self, params, wo, u, sampling="vndf", *, shape=None):
        """Importance-sample incident directions ``wi`` for ``wo``; returns ``(wi, pdf)``.

        Parameters
        ----------
        params : dict
            The parameter pytree (:meth:`params`); only the roughness (and rotation) is used.
        wo : array_like, shape (..., 3)
            Outgoing directions in the local frame.
        u : array_like of shape (..., 2) in [0, 1), or a ``jax.random`` key
            The uniforms. Given a key, ``shape + (2,)`` uniforms are drawn, ``shape``
            defaulting to ``wo.shape[:-1]``.
        sampling : {"vndf", "ndf", "vndf-caps"}
            Visible normals (Heitz 2018 for GGX, Heitz & d'Eon 2014 for Beckmann), the NDF
            (Walter 2007), or spherical caps (Dupuy & Benyoub 2023, GGX only); see
            :mod:`microfit.sampling`. Static.
        shape : tuple of int, optional
            Sample shape when ``u`` is a key.

        Returns
        -------
        wi : array, shape (..., 3)
            Unit directions (finite, possibly below the horizon).
        pdf : array, shape (...)
            Density of ``wi`` in 1/sr, equal to :meth:`pdf`; 0 for a sample below the
            horizon (or for ``wo`` below it): such a sample has weight 0, never NaN. The
            one-sample estimate of ``integral f cos`` is ``where(pdf > 0, f cos / pdf, 0)``.
        """
        _sampling.check_sampling(self.ndf, sampling)
        wo = jnp.asarray(wo)
        if _is_key(u):
            shape = wo.shape[:-1] if shape is None else tuple(shape)
            dtype = jnp.result_type(wo, *jax.tree_util.tree_leaves(params), float)
            u = jax.random.uniform(u, shape + (2,), dtype=dtype)
        return _sample_jit(self, sampling, params, wo, jnp.asarray(u))

    def pdf(self, params, wi, wo, sampling="vndf"):
        """Density (1/sr) with which :meth:`sample` draws ``wi`` given ``wo``, shape ``(...)``.

        Zero where ``wi`` or ``wo`` is at or below the horizon; over the upper hemisphere it
        integrates to the probability that a sample stays above the horizon.
        """
        _sampling.check_sampling(self.ndf, sampling)
        return _pdf_jit(self, sampling, params, wi, wo)

    def _tangent_frame(self, params, w):
        """``(w in the rotated tangent frame, alpha_x, alpha_y-or-None)``."""
        if not self.anisotropic:
            return w, params["alpha"], None
        w = rotate_z(w, params["rotation"], inverse=True)
        return w, params["alpha_x"], params["alpha_y"]

    def _from_tangent_frame(self, params, w):
        if not self.anisotropic:
            return w
        return rotate_z(w, params["rotation"])

    # ------------------------------------------------------------------ traceable forms
    # Not jitted and without the API edge's checks: for use inside a caller's own
    # jax.jit / jacfwd / vmap (the fit, the furnace, the stress harness, the benchmarks).

    def traced_sample(self, sampling, params, wo, u):
        """:meth:`sample` with uniforms ``u`` and a static ``sampling``, traceable."""
        dtype = jnp.result_type(*jax.tree_util.tree_leaves((params, wo, u)))
        wo_t, ax, ay = self._tangent_frame(params, jnp.asarray(wo, dtype))
        wi_t, pdf = _sampling.sample(
            wo_t, jnp.asarray(u, dtype), ax, ay, ndf=self.ndf, sampling=sampling
        )
        return self._from_tangent_frame(params, wi_t), pdf

    def traced_pdf(self, sampling, params, wi, wo):
        """:meth:`pdf`, traceable."""
        dtype = jnp.result_type(*jax.tree_util.tree_leaves((params, wi, wo)))
        wi_t, ax, ay = self._tangent_frame(params, jnp.asarray(wi, dtype))
        wo_t, _, _ = self._tangent_frame(params, jnp.asarray(wo, dtype))
        return _sampling.pdf(wi_t, wo_t, ax, ay, ndf=self.ndf, sampling=sampling)

    def traced_eval(self, params, wi, wo):
        """:meth:`eval`, traceable: BRDF values of shape ``(..., C)``."""
        return jnp.stack(self.traced_eval_channels(params, wi, wo), axis=-1)

    def _channels(self, params):
        sizes = {params[n].shape[-1] for n in params if SPECS[n].colour}
        sizes.discard(1)
        if len(sizes) > 1:
            raise ValueError(f"colour parameters disagree on the channel count: {sorted(sizes)}")
        return sizes.pop() if sizes else 1

    def traced_eval_channels(self, params, wi, wo):
        """The BRDF as a tuple of ``C`` arrays of shape ``(...)`` (structure of arrays)."""
        dtype = jnp.result_type(*jax.tree_util.tree_leaves((params, wi, wo)))
        return self.traced_eval_geometry(params, geometry(wi, wo, dtype))

    def traced_eval_geometry(self, params, geo):
        """The BRDF from precomputed :func:`geometry`, a tuple of ``C`` arrays.

        Everything here depends on the parameters; what does not was computed once in
        ``geo`` (a fit or a posterior evaluates the model thousands of times on one table).
        Every intermediate is an array of the batch shape, never an ``(..., 3)`` array,
        which XLA:CPU handles much better.
        """
        wi, wo, h = geo.wi, geo.wo, geo.h
        if self.anisotropic:
            ax, ay = params["alpha_x"], params["alpha_y"]
            # Express the directions in the tangent frame rotated by `rotation` (the half
            # vector of the rotated pair is the rotated half vector).
            wi, wo, h = (rotate_z(w, params["rotation"], inverse=True) for w in (wi, wo, h))
        else:
            ax, ay = params["alpha"], None
        valid, cos_d = geo.valid, geo.cos_d
        d = _ndf.D(h, ax, ay, ndf=self.ndf)
        g = self._G(wi, wo, ax, ay)
        spec = d * g * geo.inv_4cc
        if self.multiscatter:
            # Kulla-Conty 2017; anisotropic: the isotropic table at sqrt(alpha_x alpha_y).
            alpha_ms = clamp_alpha(ax)
            if ay is not None:
                alpha_ms = jnp.sqrt(alpha_ms * clamp_alpha(ay))
            lobe_ms = _energy.f_ms(geo.cos_i, geo.cos_o, alpha_ms, ndf=self.ndf)
            e_avg = _energy.albedo_avg(alpha_ms, ndf=self.ndf)
        out = []
        for ch in range(self._channels(params)):
            colour = {n: v[ch] if v.shape[-1] > 1 else v[0] for n, v in params.items()
                      if SPECS[n].colour}
            f = spec * self._F(colour, cos_d)
            if self.multiscatter:
                f = f + lobe_ms * _energy.fresnel_ms(self._F_avg(colour), e_avg)
            if self.diffuse:
                f = f + colour["diffuse_albedo"] * _INV_PI
            out.append(jnp.where(valid, f, 0.0))
        return tuple(out)

    def _G(self, wi, wo, ax, ay):
        if self.masking == "smith-correlated":
            return _masking.G_smith_correlated(wi, wo, ax, ay, ndf=self.ndf)
        if self.masking == "smith-separable":
            return _masking.G_smith_separable(wi, wo, ax, ay, ndf=self.ndf)
        # Clamped like the NDF's alpha: at alpha = 0 the square roots below have an infinite
        # derivative, and forward-mode derivatives (jacfwd, even w.r.t. f0) become 0 * inf.
        alpha = clamp_alpha(ax) if ay is None else jnp.sqrt(clamp_alpha(ax) * clamp_alpha(ay))
        r = _roughness.alpha_to_roughness(alpha, self.roughness_convention)
        lighting = "direct" if self.masking == "schlick-direct" else "ibl"
        return _masking.G_schlick(wi, wo, _masking.schlick_k(r, lighting))

    def _F_avg(self, colour):
        """Cosine-weighted average ``2 integral F(mu) mu dmu`` of the Fresnel term (one channel)."""
        if self.fresnel == "schlick":
            return _energy.fresnel_avg_schlick(colour["f0"], colour.get("f90", 1.0))
        return _energy.fresnel_avg(lambda mu: self._F(colour, mu))

    def _F(self, params, cos_d):
        return _fresnel.evaluate(self.fresnel, cos_d, params)


class Geometry(NamedTuple):
    """The parameter-independent part of the BRDF of direction pairs (structure of arrays,
    a pytree; :func:`geometry` computes it, :meth:`Model.traced_eval_geometry` reads it).

    Every field is finite: invalid pairs were replaced by the normal pair before any
    arithmetic (the double where of :mod:`microfit._numerics`). Rotating the tangent frame
    acts on the x/y components only.
    """

    valid: object
    """Both directions above the horizon (bool)."""
    wi: tuple
    """The components ``(x, y, z)`` of the incident direction."""
    wo: tuple
    """The components of the outgoing direction."""
    h: tuple
    """The components of the unit half vector."""
    cos_i: object
    """``cos theta_i``, clamped."""
    cos_o: object
    """``cos theta_o``, clamped."""
    cos_d: object
    """``wi . h``."""
    inv_4cc: object
    """``1 / (4 cos_i cos_o)``."""


def geometry(wi, wo, dtype=None, xp=jnp) -> Geometry:
    """The parameter-independent part of the BRDF of direction pairs: a :class:`Geometry`.

    ``xp=numpy`` computes it on the host (a fit's data: no program to compile for it)."""
    if dtype is None:
        dtype = xp.result_type(*jax.tree_util.tree_leaves((wi, wo)), float)
    ix, iy, iz = (xp.asarray(c, dtype) for c in components(wi, xp=xp))
    ox, oy, oz = (xp.asarray(c, dtype) for c in components(wo, xp=xp))
    valid = (iz > 0) & (oz > 0)
    ix, iy, ox, oy = (xp.where(valid, v, xp.zeros((), dtype)) for v in (ix, iy, ox, oy))
    iz, oz = (xp.where(valid, v, xp.ones((), dtype)) for v in (iz, oz))
    cos_i, cos_o = clamp_cos(iz, xp), clamp_cos(oz, xp)
    hx, hy, hz = ix + ox, iy + oy, iz + oz  # hz > 0 for valid pairs
    inv_len = 1.0 / xp.sqrt(hx * hx + hy * hy + hz * hz)
    hx, hy, hz = hx * inv_len, hy * inv_len, hz * inv_len
    return Geometry(valid=valid, wi=(ix, iy, iz), wo=(ox, oy, oz), h=(hx, hy, hz),
                    cos_i=cos_i, cos_o=cos_o, cos_d=ix * hx + iy * hy + iz * hz,
                    inv_4cc=1.0 / (4.0 * cos_i * cos_o))


@partial(jax.jit, static_argnums=0)
def _eval_jit(model, params, wi, wo):
    return model.traced_eval(params, wi, wo)


@partial(jax.jit, static_argnums=(0, 1))
def _sample_jit(model, sampling, params, wo, u):
    return model.traced_sample(sampling, params, wo, u)


@partial(jax.jit, static_argnums=(0, 1))
def _pdf_jit(model, sampling, params, wi, wo):
    return model.traced_pdf(sampling, params, wi, wo)


def _is_key(u):
    """Whether ``u`` is a ``jax.random`` key (typed, or a raw ``uint32[2]``), not uniforms."""
    dtype = getattr(u, "dtype", None)
    if dtype is None:
        return False
    if jax.dtypes.issubdtype(dtype, jax.dtypes.prng_key):
        return True
    return dtype == jnp.uint32 and tuple(u.shape) == (2,)


def _check_range(name, arr):
    """Range check at the API edge (skipped for traced values)."""
    try:
        values = np.asarray(arr)
    except Exception:  # a tracer inside jit: nothing to check here
        return
    spec = SPECS[name]
    lower = 0.0 if name.startswith("alpha") else spec.lower
    if name == "rotation":
        if not np.all(np.isfinite(values)):
            raise ValueError(f"rotation must be finite, got {values}")
        return
    if not np.all(np.isfinite(values)) or np.any(values < lower) or np.any(values > spec.upper):
        raise ValueError(f"{name} = {values} is outside [{lower}, {spec.upper}] ({spec.doc})")
