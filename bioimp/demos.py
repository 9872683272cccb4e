"""Synthetic joint-space demonstrations (the input of stage 1, paper Sec. 3.1.2).

No recorded Baxter demonstrations are public, so bioimp synthesises human-like ones: a minimum-jerk
profile (Flash and Hogan, 1985), the classic model of a human point-to-point reach, optionally with a
smooth sinusoidal detour that starts and ends at rest. All functions return numpy float64 arrays of
joint angles in rad, one row per sample.
"""

from __future__ import annotations

import numpy as np

from bioimp.errors import BioimpError


def minimum_jerk(start, goal, duration: float, dt: float) -> np.ndarray:
    """Minimum-jerk joint trajectory from ``start`` to ``goal``, at rest at both ends.

    Args:
      start: (n,) start angles, rad.
      goal: (n,) goal angles, rad.
      duration: movement time, s.
      dt: sample period, s.

    Returns:
      (T, n) angles, T = round(duration / dt) + 1, sampled at t = 0, dt, ..., duration.
    """
    if duration <= 0 or dt <= 0:
        raise BioimpError(
            f"duration and dt must be positive, got duration={duration}, dt={dt}"
        )
    start, goal = (
        np.atleast_1d(np.asarray(start, float)),
        np.atleast_1d(np.asarray(goal, float)),
    )
    n_samples = round(duration / dt) + 1
    r = np.linspace(0.0, 1.0, n_samples)[:, None]
    blend = 10 * r**3 - 15 * r**4 + 6 * r**5
    return start + (goal - start) * blend


def detour(n_samples: int, amplitude, cycles: float = 1.0) -> np.ndarray:
    """A smooth (T, n) offset that is zero, with zero velocity, at both ends.

    ``amplitude * sin(2 pi cycles r) * sin(pi r)^2`` with r in [0, 1]: added to a minimum-jerk reach it
    gives a curved, still rest-to-rest demonstration.
    """
    amplitude = np.atleast_1d(np.asarray(amplitude, float))
    r = np.linspace(0.0, 1.0, n_samples)[:, None]
    return amplitude * np.sin(2 * np.pi * cycles * r) * np.sin(np.pi * r) ** 2


def reach_with_detour(
    start, goal, duration: float, dt: float, amplitude, cycles: float = 1.0
):
    """Minimum-jerk reach plus a sinusoidal detour: the test and demo movement of bioimp."""
    base = minimum_jerk(start, goal, duration, dt)
    return base + detour(len(base), amplitude, cycles)
