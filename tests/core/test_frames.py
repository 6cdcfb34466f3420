"""Frames: spherical <-> vectors, half vector, reflection, rotation, Rusinkiewicz."""

import math

import numpy as np
import pytest

from helpers import random_direction_pairs, sph, unit
from microfit import frames


def test_spherical_round_trip_and_convention():
    rng = np.random.default_rng(0)
    theta = rng.uniform(0.0, math.pi, 500)
    phi = rng.uniform(-math.pi, math.pi, 500)
    w = np.asarray(frames.spherical_to_vector(theta, phi))
    np.testing.assert_allclose(w, sph(theta, phi), rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0, rtol=1e-15)
    t2, p2 = (np.asarray(x) for x in frames.vector_to_spherical(w))
    np.testing.assert_allclose(t2, theta, atol=1e-12)
    np.testing.assert_allclose(p2, phi, atol=1e-12)
    # phi is counter-clockwise from the tangent x: phi = pi/2 is +y
    np.testing.assert_allclose(frames.spherical_to_vector(math.pi / 2, math.pi / 2), [0, 1, 0],
                               atol=1e-15)
    assert frames.spherical_to_vector(np.zeros((4, 5)), 0.3).shape == (4, 5, 3)


def test_half_vector_bisects_and_reflect_is_an_involution():
    wi, wo = random_direction_pairs(1, 300)
    h = np.asarray(frames.half_vector(wi, wo))
    np.testing.assert_allclose(np.linalg.norm(h, axis=-1), 1.0, rtol=1e-14)
    np.testing.assert_allclose(np.sum(wi * h, -1), np.sum(wo * h, -1), rtol=1e-13)
    # wi is the mirror of wo about h, and reflecting twice is the identity
    np.testing.assert_allclose(frames.reflect(wo, h), wi, atol=1e-13)
    np.testing.assert_allclose(frames.reflect(frames.reflect(wi, h), h), wi, atol=1e-13)


def test_rotate_z_composes_inverts_and_shifts_phi():
    w = unit(np.random.default_rng(2).normal(size=(100, 3)))
    a, b = 0.7, -2.1
    np.testing.assert_allclose(frames.rotate_z(frames.rotate_z(w, a), b), frames.rotate_z(w, a + b),
                               atol=1e-14)
    np.testing.assert_allclose(frames.rotate_z(frames.rotate_z(w, a), -a), w, atol=1e-14)
    theta, phi = frames.vector_to_spherical(w)
    t2, p2 = frames.vector_to_spherical(frames.rotate_z(w, a))
    np.testing.assert_allclose(t2, theta, atol=1e-13)
    np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(p2) - phi - a))), 0.0, atol=1e-12)
    np.testing.assert_allclose(frames.rotate_z([1.0, 0.0, 0.0], math.pi / 2), [0, 1, 0], atol=1e-15)


def test_rusinkiewicz_round_trip_from_vectors():
    wi, wo = random_direction_pairs(3, 400)
    th, ph, td, pd = frames.rusinkiewicz_from_vectors(wi, wo)
    wi2, wo2 = frames.vectors_from_rusinkiewicz(th, ph, td, pd)
    np.testing.assert_allclose(wi2, wi, atol=1e-12)
    np.testing.assert_allclose(wo2, wo, atol=1e-12)
    # theta_h is the angle of the half vector, theta_d the angle between wi and h
    h = unit(wi + wo)
    np.testing.assert_allclose(np.cos(th), h[:, 2], atol=1e-12)
    np.testing.assert_allclose(np.cos(td), np.sum(wi * h, -1), atol=1e-12)


def test_rusinkiewicz_round_trip_from_angles():
    rng = np.random.default_rng(4)
    th = rng.uniform(0.01, 1.4, 300)
    ph = rng.uniform(-3.1, 3.1, 300)
    td = rng.uniform(0.01, 1.4, 300)
    pd = rng.uniform(-3.1, 3.1, 300)
    angles = frames.rusinkiewicz_from_vectors(*frames.vectors_from_rusinkiewicz(th, ph, td, pd))
    for got, want in zip(angles, (th, ph, td, pd)):
        np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(got) - want))), 0.0,
                                   atol=1e-10)


def test_rusinkiewicz_symmetries():
    """Swapping wi and wo keeps h and theta_d and turns phi_d by pi; wi = wo gives theta_d = 0."""
    wi, wo = random_direction_pairs(5, 200)
    a = frames.rusinkiewicz_from_vectors(wi, wo)
    b = frames.rusinkiewicz_from_vectors(wo, wi)
    np.testing.assert_allclose(b[0], a[0], atol=1e-12)
    np.testing.assert_allclose(b[2], a[2], atol=1e-12)
    np.testing.assert_allclose(np.angle(np.exp(1j * (np.asarray(b[3]) - a[3] - math.pi))), 0.0,
                               atol=1e-10)
    th, ph, td, pd = frames.rusinkiewicz_from_vectors(wi, wi)
    np.testing.assert_allclose(td, 0.0, atol=1e-7)
    np.testing.assert_allclose(np.cos(th), wi[:, 2], atol=1e-12)


@pytest.mark.parametrize("w", [[0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
def test_components_and_safe_poles(w):
    x, y, z = frames.components(np.array(w))
    assert (float(x), float(y), float(z)) == tuple(w)
    theta, phi = frames.vector_to_spherical(np.array(w))
    assert np.isfinite(float(theta)) and np.isfinite(float(phi))


def test_numpy_namespace_gives_the_same_vectors_in_float64():
    theta = np.linspace(0.1, 1.5, 7)  # not the pole, where phi is undefined
    phi = np.linspace(-3.0, 3.0, 7)
    w = frames.spherical_to_vector(theta, phi, xp=np)
    assert isinstance(w, np.ndarray) and w.dtype == np.float64
    np.testing.assert_allclose(np.linalg.norm(w, axis=-1), 1.0, rtol=0, atol=1e-15)
    t2, p2 = frames.vector_to_spherical(w, xp=np)
    np.testing.assert_allclose(t2, theta, atol=1e-14)
    np.testing.assert_allclose(p2, phi, atol=1e-14)
