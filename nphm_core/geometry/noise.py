"""Smooth random fields in 3D (random Fourier features), for procedural surface detail."""
from __future__ import annotations

import numpy as np


def fourier_noise(
    points: np.ndarray, wavelengths: tuple[float, ...], rng: np.random.Generator, waves_per_band: int = 8
) -> np.ndarray:
    """A zero-mean, roughly unit-variance random field sampled at ``points``.

    Args:
        points: (N, 3) positions, any units.
        wavelengths: band wavelengths in the units of ``points``; bands are summed with
            amplitude proportional to wavelength (rougher at coarse scales).
        rng: source of the random directions and phases.
        waves_per_band: plane waves per band.

    Returns:
        (N,) float64 field values.
    """
    points = points.astype(np.float32)  # float32 halves the cost on millions of points
    total = np.zeros(points.shape[0])
    norm = 0.0
    for wavelength in wavelengths:
        directions = rng.normal(size=(waves_per_band, 3))
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        phases = rng.uniform(0.0, 2.0 * np.pi, waves_per_band)
        frequencies = (directions * (2.0 * np.pi / wavelength)).astype(np.float32)
        band = np.cos(points @ frequencies.T + phases.astype(np.float32)).sum(axis=1)
        total += wavelength * band
        norm += wavelength**2 * waves_per_band / 2.0
    return total / np.sqrt(norm)
