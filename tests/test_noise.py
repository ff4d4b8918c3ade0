"""Bearing noise: seeded angular noise on the unit sphere, tangent std ≈ sigma."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sitl_shim.bearing_noise import perturb


def tangent_basis(g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = np.array([1.0, 0, 0]) if abs(g[0]) < 0.9 else np.array([0, 1.0, 0])
    t1 = np.cross(g, a)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(g, t1)


@pytest.mark.parametrize("sigma_deg", [0.2, 1.0, 5.0])
def test_tangent_component_std_is_sigma(sigma_deg: float) -> None:
    g = np.array([0.3, -0.5, 0.8])
    g /= np.linalg.norm(g)
    rng = np.random.default_rng(11)
    out = perturb(np.tile(g, (20000, 1)), sigma_deg, rng)
    t1, t2 = tangent_basis(g)
    sigma = math.radians(sigma_deg)
    for t in (t1, t2):
        comp = out @ t
        assert np.std(comp) == pytest.approx(sigma, rel=0.03)
        assert abs(np.mean(comp)) < 4 * sigma / math.sqrt(20000)
    ang = np.arccos(np.clip(out @ g, -1, 1))
    assert np.mean(ang) == pytest.approx(sigma * math.sqrt(math.pi / 2), rel=0.03)  # Rayleigh
    np.testing.assert_allclose(np.linalg.norm(out, axis=1), 1.0, atol=1e-12)


def test_single_vector_and_zero_sigma() -> None:
    g = np.array([0.0, 0.0, 1.0])
    rng = np.random.default_rng(0)
    out = perturb(g, 0.5, rng)
    assert out.shape == (3,)
    assert np.linalg.norm(out) == pytest.approx(1.0, abs=1e-12)
    assert 0 < math.degrees(math.acos(out @ g)) < 5 * 0.5
    same = perturb(g, 0.0, rng)
    np.testing.assert_array_equal(same, g)
    assert same is not g


def test_seeded_reproducibility() -> None:
    g = np.tile([1.0, 0.0, 0.0], (50, 1))
    a = perturb(g, 0.3, np.random.default_rng(5))
    b = perturb(g, 0.3, np.random.default_rng(5))
    c = perturb(g, 0.3, np.random.default_rng(6))
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-4
