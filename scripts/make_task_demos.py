"""Synthesise the built-in tasks' demonstrations (package data under bioimp/tasks/data/).

No recorded demonstrations of the paper's experiments are public (Sec. 4), so each one is a chain of
human-like minimum-jerk strokes (`bioimp.demos.via_points`, Flash and Hogan 1985) between poses
chosen to match the paper's description, plus a smooth detour on the reach so the path is curved as
a demonstrator's hand is. They are sampled at 100 Hz, the rate of Baxter's joint-state stream, and
resampled to the 2000 Hz control rate on load. Run from the repository root:

    python scripts/make_task_demos.py

and commit the CSVs it writes. Joint order: S0, S1, E0, E1, W0, W1, W2 (rad).
"""

from __future__ import annotations

import pathlib

import numpy as np

from bioimp import demos

RATE_HZ = 100.0
NEUTRAL = np.array(
    [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]
)  # the model's `neutral` keyframe
NAMES = ("S0", "S1", "E0", "E1", "W0", "W1", "W2")
OUT = pathlib.Path(__file__).resolve().parent.parent / "bioimp" / "tasks" / "data"


def pouring() -> np.ndarray:
    """Sec. 4.1: reach to the glass (0-2.5 s, W2 still), pour by rotating W2 (2.5-4 s), hold to 5 s."""
    reach = NEUTRAL + np.array([0.72, 0.4, -0.48, 0.56, 0.48, -0.72, 0.0])
    pour = reach + np.array([0.0, 0.0, 0.05, 0.0, 0.1, -0.15, -1.5])
    demo = demos.via_points(
        [NEUTRAL, reach, pour, pour], [0.0, 2.5, 4.0, 5.0], 1 / RATE_HZ
    )
    n_reach = round(2.5 * RATE_HZ) + 1
    demo[:n_reach] += demos.detour(n_reach, [0.2, 0.1, 0.2, 0.0, 0.2, 0.0, 0.0])
    return demo


def handover() -> np.ndarray:
    """Sec. 4.2: reach towards the partner with shoulder and elbow (0-2 s), hold while the partner
    takes the object (hand-over at 2.5 s), hold to 4 s. The wrist barely moves."""
    give = NEUTRAL + np.array([0.5, 0.3, 0.05, -0.45, 0.01, 0.02, 0.0])
    demo = demos.via_points([NEUTRAL, give, give], [0.0, 2.0, 4.0], 1 / RATE_HZ)
    n_reach = round(2.0 * RATE_HZ) + 1
    demo[:n_reach] += demos.detour(n_reach, [0.08, 0.04, 0.0, 0.0, 0.0, 0.0, 0.0])
    return demo


def write(name: str, demo: np.ndarray) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"{name}.csv"
    np.savetxt(
        path, demo, delimiter=",", fmt="%.6f", header=",".join(NAMES), comments=""
    )
    print(f"wrote {path} ({len(demo)} samples at {RATE_HZ:g} Hz)")


if __name__ == "__main__":
    write("pouring", pouring())
    write("handover", handover())
