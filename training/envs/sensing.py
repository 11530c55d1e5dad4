"""Pieces of the gate world's sensing that hold their own state: the per-copy detection-noise
blocks, and the raw-detection memory behind the ``"raw"`` observation (see ``core``)."""

from __future__ import annotations

import math

import numpy as np

NOISE_BLOCK_STEPS = 256


class NoiseBlocks:
    """Detection noise drawn ``NOISE_BLOCK_STEPS`` frames at a time per copy (refilled when used
    up, discarded at reset), so a frame gathers every copy's noise with one fancy index instead
    of N generator calls."""

    def __init__(self, n: int, n_gates: int) -> None:
        self.n_gates = n_gates
        self._normal = np.zeros((n, NOISE_BLOCK_STEPS, n_gates, 3))  # standard normals
        self._uniform = np.zeros((n, NOISE_BLOCK_STEPS, n_gates))
        self._ptr = np.full(n, NOISE_BLOCK_STEPS, dtype=np.int64)
        self._arange = np.arange(n)

    def discard(self, mask: np.ndarray) -> None:
        """The next frame of the copies in ``mask`` draws a fresh block."""
        self._ptr[mask] = NOISE_BLOCK_STEPS

    def draw(self, mask: np.ndarray, rngs: list[np.random.Generator]
             ) -> tuple[np.ndarray, np.ndarray]:
        """One frame (normals (N, G, 3), uniforms (N, G)) for every copy; only the copies in
        ``mask`` consume it, each refilling from its own generator."""
        g = self.n_gates
        for i in np.flatnonzero(mask & (self._ptr >= NOISE_BLOCK_STEPS)):
            rng = rngs[i]
            self._normal[i] = rng.standard_normal((NOISE_BLOCK_STEPS, g, 3))
            self._uniform[i] = rng.random((NOISE_BLOCK_STEPS, g))
            self._ptr[i] = 0
        ptr = np.minimum(self._ptr, NOISE_BLOCK_STEPS - 1)
        eps = self._normal[self._arange, ptr]
        u = self._uniform[self._arange, ptr]
        self._ptr += mask
        return eps, u


class RawDetections:
    """The latest and the previous detection (world frame) of every gate, with their times."""

    def __init__(self, n: int, n_gates: int) -> None:
        self.last_m = np.full((n, n_gates, 3), math.nan)
        self.prev_m = np.full((n, n_gates, 3), math.nan)
        self.last_t_s = np.full((n, n_gates), math.nan)
        self.prev_t_s = np.full((n, n_gates), math.nan)

    def reset(self, mask: np.ndarray) -> None:
        for arr in (self.last_m, self.prev_m, self.last_t_s, self.prev_t_s):
            arr[mask] = math.nan

    def record(self, z: np.ndarray, detected: np.ndarray, t_s: np.ndarray) -> None:
        """Detections ``z`` (N, G, 3) where ``detected`` (N, G), made at times ``t_s`` (N,)."""
        t = np.broadcast_to(t_s[:, None], detected.shape)
        self.prev_m[detected] = self.last_m[detected]
        self.prev_t_s[detected] = self.last_t_s[detected]
        self.last_m[detected] = z[detected]
        self.last_t_s[detected] = t[detected]

    def gate_velocity_m_s(self) -> np.ndarray:
        """Finite difference of the last two detections (N, G, 3); zero until there are two."""
        dt = self.last_t_s - self.prev_t_s
        have_two = np.isfinite(dt) & (dt > 0.0)
        vel = np.zeros_like(self.last_m)
        vel[have_two] = (self.last_m - self.prev_m)[have_two] / dt[have_two, None]
        return vel

    def seen(self) -> np.ndarray:
        """(N, G): the gate was detected at least once this episode."""
        return np.isfinite(self.last_t_s)
