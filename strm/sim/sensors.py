"""Error models for the simulated RTK receiver and phone GPS (metres, in the world frame)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from strm.sim.world import World


@dataclass(frozen=True)
class Measured:
    x: np.ndarray
    y: np.ndarray
    h_acc: np.ndarray  # what the receiver reports (1-sigma horizontal, metres)
    keep: np.ndarray  # False where the receiver logged nothing (an outage)


def ou_process(rng: np.random.Generator, t: np.ndarray, sigma: float, tau_s: float) -> np.ndarray:
    """Ornstein-Uhlenbeck process: a slowly varying bias with stationary std sigma."""
    out = np.empty(len(t))
    out[0] = rng.normal(0, sigma)
    dt = np.diff(t, prepend=t[0])
    for i in range(1, len(t)):
        a = np.exp(-dt[i] / tau_s)
        out[i] = a * out[i - 1] + np.sqrt(1 - a * a) * sigma * rng.normal()
    return out


def _stretches(rng: np.random.Generator, t: np.ndarray, count: int, length_s: tuple[float, float]) -> np.ndarray:
    mask = np.zeros(len(t), bool)
    span = t[-1] - t[0]
    for _ in range(count):
        length = rng.uniform(*length_s)
        start = t[0] + rng.uniform(0.1, 0.9) * max(span - length, 0.0)
        mask |= (t >= start) & (t < start + length)
    return mask


def rtk(rng: np.random.Generator, t: np.ndarray, x: np.ndarray, y: np.ndarray) -> Measured:
    """cm-level fixes; a few degraded stretches (float/DGPS, h_acc 6-20 m) and one outage."""
    span = t[-1] - t[0]
    n_bad = max(1, int(round(span / 400.0)))
    bad = _stretches(rng, t, n_bad, (min(10.0, span / 10), min(40.0, span / 5)))
    outage = _stretches(rng, t, 1, (3.0, 6.0)) & ~bad
    h_acc = rng.uniform(0.01, 0.03, len(t))
    h_acc[bad] = rng.uniform(6.0, 20.0) * rng.uniform(0.8, 1.2, int(bad.sum()))
    sigma = h_acc / np.sqrt(2)
    # Degraded fixes wander slowly (correlated), good ones are white cm noise.
    ex = np.where(bad, ou_process(rng, t, 1.0, 10.0) * sigma, rng.normal(0, 1, len(t)) * sigma)
    ey = np.where(bad, ou_process(rng, t, 1.0, 10.0) * sigma, rng.normal(0, 1, len(t)) * sigma)
    return Measured(x + ex, y + ey, h_acc, ~outage)


def canyon_height(world: World, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The tallest building within ~12 m of each point, metres."""
    canyon = np.zeros(len(x))
    for dx in (-12.0, 0.0, 12.0):
        for dy in (-12.0, 0.0, 12.0):
            r, c = world.cell(x + dx, y + dy)
            canyon = np.maximum(canyon, world.height[r, c])
    return canyon


def phone(rng: np.random.Generator, t: np.ndarray, x: np.ndarray, y: np.ndarray,
          canyon: np.ndarray | None = None) -> Measured:
    """Slow bias (OU, 2 m, 60 s) + white noise (0.8 m) + urban-canyon outliers.

    Outliers (8-30 m, multipath) get likelier next to tall buildings: the probability
    grows with `canyon`, the tallest building within ~12 m (none: open sky).
    """
    bx, by = ou_process(rng, t, 2.0, 60.0), ou_process(rng, t, 2.0, 60.0)
    nx, ny = rng.normal(0, 0.8, len(t)), rng.normal(0, 0.8, len(t))
    canyon = np.zeros(len(t)) if canyon is None else np.asarray(canyon, np.float64)
    p_out = 0.01 + 0.08 * np.clip(canyon / 40.0, 0, 1)
    out = rng.random(len(t)) < p_out
    size = rng.uniform(8.0, 30.0, len(t))
    ang = rng.uniform(0, 2 * np.pi, len(t))
    ox, oy = np.where(out, size * np.cos(ang), 0.0), np.where(out, size * np.sin(ang), 0.0)
    # What a phone reports: a smoothed, optimistic accuracy figure.
    h_acc = np.round(3.0 + 0.1 * canyon + rng.uniform(0, 2, len(t)), 1)
    return Measured(x + bx + nx + ox, y + by + ny + oy, h_acc, np.ones(len(t), bool))
