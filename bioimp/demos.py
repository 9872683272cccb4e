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


def via_points(poses, times, dt: float) -> np.ndarray:
    """A chain of minimum-jerk sub-movements through ``poses``, at rest at each of them.

    Human discrete movements decompose into such rest-to-rest strokes; a pose repeated gives a
    hold. ``times`` are the instants (s) of the poses, starting at 0 and strictly increasing.

    Returns:
      (T, n) angles sampled every ``dt`` from 0 to ``times[-1]``.
    """
    poses = np.asarray(poses, float)
    times = np.asarray(times, float)
    if poses.ndim != 2 or len(poses) != len(times) or len(times) < 2:
        raise BioimpError(
            f"via_points: need (m, n) poses with m >= 2 matching {len(times)} times, "
            f"got poses {poses.shape}"
        )
    if times[0] != 0.0 or np.any(np.diff(times) <= 0):
        raise BioimpError("via_points: times must start at 0 and increase strictly")
    t = np.arange(round(times[-1] / dt) + 1) * dt
    seg = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2)
    r = np.clip((t - times[seg]) / (times[seg + 1] - times[seg]), 0.0, 1.0)[:, None]
    blend = 10 * r**3 - 15 * r**4 + 6 * r**5
    return poses[seg] + (poses[seg + 1] - poses[seg]) * blend
