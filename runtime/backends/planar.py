"""The planner's own plant: the agents' points under a zero-order hold (paper Sec. V-A).

φ_{k+1} = φ_k + Δt (u_k + n_k) with the commanded velocity u_k held for one planner period and
optional white input noise n_k: `noise_db` = X sets the noise power per velocity component to
10^(X/10) (m/s)² (MATLAB's awgn with a 0 dB reference), so −43 dB is σ ≈ 7.1 mm/s.
"""

from __future__ import annotations

import numpy as np

from .base import Backend


def noise_sigma(noise_db: float) -> float:
    """σ [m/s] per component of white noise with power 10^(X/10) (m/s)²."""
    return float(np.sqrt(10.0 ** (noise_db / 10.0)))


class PlanarPoints(Backend):
    """N planar points (the pair: N = 2): read() → φ (2N,) [m]; write([u (2N,) m/s]); the plant
    is its own truth."""

    def __init__(self, phi0: np.ndarray, dt: float, noise_db: float | None = None, seed: int = 0):
        self.phi = np.asarray(phi0, dtype=float).copy()
        self.n_robots = len(self.phi) // 2
        self.dt = dt
        self._sigma = noise_sigma(noise_db) if noise_db is not None else 0.0
        self._rng = np.random.default_rng(seed)
        self._u = np.zeros_like(self.phi)
        self._k = 0

    def read(self) -> np.ndarray:
        return self.phi.copy()

    def truth(self) -> np.ndarray:
        return self.phi.copy()

    def write(self, commands) -> None:
        self._u[:] = commands[0]

    def step(self) -> None:
        noise = self._rng.normal(0.0, self._sigma, len(self.phi)) if self._sigma > 0 else 0.0
        self.phi += self.dt * (self._u + noise)
        self._k += 1

    @property
    def time(self) -> float:
        return self._k * self.dt
