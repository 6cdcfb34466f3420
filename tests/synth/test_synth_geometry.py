"""data_synth.geometries: coverage, minimum elevation, MERL spacing, concentration, determinism."""

import math

import numpy as np
import pytest

from data_synth import geometries as G


def _rng(seed=0):
    return np.random.default_rng(seed)


def _angle_between(a, b):
    return np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0))


@pytest.mark.parametrize("name", list(G.GEOMETRIES))
@pytest.mark.parametrize("min_elevation", [0.5, 10.0])
def test_every_direction_is_a_unit_vector_above_the_minimum_elevation(name, min_elevation):
    geo = G.make_geometry(name, 3000, _rng(), min_elevation=min_elevation)
    assert geo.n > 0
    assert geo.wi.shape == geo.wo.shape == (geo.n, 3)
    zmin = math.sin(math.radians(min_elevation))
    for w in (geo.wi, geo.wo):
        np.testing.assert_allclose(np.linalg.norm(w, axis=1), 1.0, atol=1e-12)
        assert w[:, 2].min() >= zmin - 1e-12
    assert geo.params["min_elevation"] == min_elevation


def test_goniometer_grid_counts_and_incidences():
    geo = G.goniometer(theta_i=[0.0, 30.0, 60.0], phi_i=[0.0, 90.0], n_theta_o=5, n_phi_o=12)
    # theta_i = 0 is measured once, the others at both azimuths: 5 incidences.
    assert geo.n == 5 * (1 + 5 * 12)
    theta_i, phi_i = G.angles(geo.wi)
    got = sorted({(round(math.degrees(t), 9), round(math.degrees(p), 9) % 360)
                  for t, p in zip(theta_i, phi_i)})
    assert got == [(0.0, 0.0), (30.0, 0.0), (30.0, 90.0), (60.0, 0.0), (60.0, 90.0)]
    theta_o, _ = G.angles(geo.wo)
    np.testing.assert_allclose(theta_o.max(), math.radians(88.0))


def test_goniometer_sizes_itself_from_samples():
    geo = G.goniometer(2000)
    assert abs(geo.n - 2000) / 2000 < 0.1


def test_goniometer_rejects_incidence_below_min_elevation():
    with pytest.raises(ValueError, match="theta_i = 89"):
        G.goniometer(theta_i=[89.0], min_elevation=5.0)


def test_in_plane_exitant_directions_lie_in_the_plane_of_incidence():
    geo = G.in_plane(600, theta_i=[20.0, 50.0], phi_i=[35.0])
    # wi, wo and the normal are coplanar: the z component of wi x wo vanishes.
    cross_z = geo.wi[:, 0] * geo.wo[:, 1] - geo.wi[:, 1] * geo.wo[:, 0]
    np.testing.assert_allclose(cross_z, 0.0, atol=1e-12)
    # Both sides of the normal are measured, including the mirror direction.
    mirror = geo.wi * np.array([-1.0, -1.0, 1.0])
    assert _angle_between(geo.wo, mirror).min() < math.radians(0.5)


@pytest.mark.parametrize("sampling", ["uniform", "cosine"])
def test_random_pairs_follow_their_density(sampling):
    n, e = 100_000, 5.0
    zmin = math.sin(math.radians(e))
    geo = G.random_pairs(n, sampling=sampling, min_elevation=e, rng=_rng(3))
    z = np.concatenate([geo.wi[:, 2], geo.wo[:, 2]])
    if sampling == "uniform":  # z ~ U[zmin, 1]
        mean, var = (1 + zmin) / 2, (1 - zmin) ** 2 / 12
    else:  # density 2 z / (1 - zmin^2) on [zmin, 1]
        mean = 2 / 3 * (1 - zmin**3) / (1 - zmin**2)
        var = 0.5 * (1 - zmin**4) / (1 - zmin**2) - mean**2
    assert abs(z.mean() - mean) < 4 * math.sqrt(var / z.size)
    # phi uniform: E[cos phi] = E[sin phi] = 0.
    _, phi = G.angles(geo.wi)
    assert abs(np.cos(phi).mean()) < 4 / math.sqrt(2 * n)
    assert abs(np.sin(phi).mean()) < 4 / math.sqrt(2 * n)


def test_merl_theta_h_spacing_matches_merl_files():
    from microfit.io.merl import merl_cell_angles

    theta_h = G.merl_theta_h(90)
    np.testing.assert_array_equal(theta_h, merl_cell_angles()[0][:, 0, 0])
    # The MERL index map sqrt(theta_h / (pi/2)) * 90 gives back 0..89.
    np.testing.assert_allclose(np.sqrt(theta_h / (math.pi / 2)) * 90, np.arange(90), atol=1e-12)
    # Non-linear: dense near the specular peak.
    steps = np.diff(theta_h)
    assert np.all(np.diff(steps) > 0)


@pytest.mark.parametrize("anisotropic", [False, True])
def test_merl_grid_directions_sit_on_the_half_difference_grid(anisotropic):
    from microfit.frames import rusinkiewicz_from_vectors
    import jax

    kw = dict(n_theta_h=12, n_theta_d=10, n_phi_d=16)
    if anisotropic:
        kw["n_phi_h"] = 8
    geo = G.merl_grid(anisotropic=anisotropic, min_elevation=1.0, **kw)
    with jax.enable_x64(True):
        th, ph, td, pd = (np.asarray(a) for a in rusinkiewicz_from_vectors(geo.wi, geo.wo))
    i = np.sqrt(th / (math.pi / 2)) * 12
    np.testing.assert_allclose(i, np.round(i), atol=1e-6)
    assert set(np.round(i).astype(int)) == set(range(12))
    j = td / (math.pi / 2) * 10
    np.testing.assert_allclose(j, np.round(j), atol=1e-6)
    # phi_d is undefined at theta_d = 0, and at theta_h = 0 only phi_h + phi_d is.
    defined = (td > 1e-9) & ((th > 1e-9) | (not anisotropic))
    k = np.mod(pd[defined], math.pi) / math.pi * 16
    k = np.where(np.round(k) == 16, 0.0, k)
    np.testing.assert_allclose(k, np.round(k), atol=1e-6)
    if anisotropic:
        # phi_h is undefined at theta_h = 0; elsewhere on the 8-step grid of [0, 2 pi).
        m = np.mod(ph[th > 1e-9], 2 * math.pi) / (2 * math.pi) * 8
        np.testing.assert_allclose(np.abs(m - np.round(m)), 0.0, atol=1e-6)
        assert len(set(np.round(m).astype(int) % 8)) == 8
    full = 12 * 10 * 16 * (8 if anisotropic else 1)
    assert 0 < geo.n < full  # cells below the horizon are dropped


def test_specular_samples_concentrate_around_the_mirror_direction():
    spec = G.specular(20_000, spread=0.15, background=0.1, rng=_rng(5))
    rand = G.random_pairs(20_000, rng=_rng(5))

    def near_mirror(geo):
        mirror = geo.wi * np.array([-1.0, -1.0, 1.0])
        return (_angle_between(geo.wo, mirror) < 0.6).mean()

    assert near_mirror(spec) > 0.7
    assert near_mirror(rand) < 0.3
    assert spec.n == 20_000


@pytest.mark.parametrize("name", ["random", "specular"])
def test_random_geometries_are_deterministic(name):
    a = G.make_geometry(name, 500, _rng(11))
    b = G.make_geometry(name, 500, _rng(11))
    c = G.make_geometry(name, 500, _rng(12))
    np.testing.assert_array_equal(a.wi, b.wi)
    np.testing.assert_array_equal(a.wo, b.wo)
    assert not np.array_equal(a.wi, c.wi)


def test_bad_geometry_input_names_the_problem():
    with pytest.raises(ValueError, match="unknown geometry 'moon'"):
        G.make_geometry("moon", 10, _rng())
    with pytest.raises(ValueError, match="unknown option.*spread.*goniometer"):
        G.make_geometry("goniometer", 10, _rng(), spread=0.1)
    with pytest.raises(ValueError, match="sampling"):
        G.make_geometry("random", 10, _rng(), sampling="gaussian")
    with pytest.raises(ValueError, match="min_elevation"):
        G.make_geometry("random", 10, _rng(), min_elevation=95.0)
