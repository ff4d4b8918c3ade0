"""Seeded angular noise on unit bearings (pure).

``perturb(g, sigma_deg, rng)`` rotates each unit vector by an angle drawn from a Rayleigh law
with scale ``sigma_deg`` about a uniformly random axis normal to it; each tangent-plane
component of the error then has standard deviation ``sigma_deg`` (in radians, small angles).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def perturb(g: FloatArray, sigma_deg: float, rng: np.random.Generator) -> FloatArray:
    """Noisy copy of unit bearings ``g`` (``(3,)`` or ``(m, 3)``), still unit norm."""
    g = np.asarray(g, dtype=float)
    if sigma_deg <= 0:
        return g.copy()
    flat = g.reshape(-1, 3)
    sigma = math.radians(sigma_deg)
    # tangent-plane Gaussian: project an isotropic 3-D Gaussian onto the plane normal to g
    w = rng.normal(0.0, sigma, size=flat.shape)
    w -= flat * np.sum(w * flat, axis=1, keepdims=True)
    ang = np.linalg.norm(w, axis=1, keepdims=True)
    axis_dir = np.divide(w, ang, out=np.zeros_like(w), where=ang > 0)
    out = flat * np.cos(ang) + axis_dir * np.sin(ang)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    return out.reshape(g.shape)
