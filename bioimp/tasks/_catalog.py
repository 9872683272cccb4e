"""The built-in tasks' names, durations and descriptions, apart from the code that builds them
(no NumPy, JAX or MuJoCo import): ``bioimp tasks`` lists them without loading the simulator."""

from __future__ import annotations

from typing import NamedTuple

SAW_PERIOD_S = 2.0  # one push-pull stroke
SAW_STROKES_N = (
    8.0,
    13.0,
    10.0,
    16.0,
    12.0,
)  # peak force of each stroke: the partner varies it
SAW_DURATION_S = SAW_PERIOD_S * len(SAW_STROKES_N)


class Entry(NamedTuple):
    duration: float  # s
    description: str


CATALOG = {
    "pouring": Entry(
        5.0,
        "Sec. 4.1: simulated water pouring in free motion; a reach with every joint but W2 "
        "(0-2.5 s), then the pouring rotation of W2 (2.5-4 s), then a hold",
    ),
    "handover": Entry(
        4.0,
        "Sec. 4.2: a demonstrated hand-over played back with a 0.5 kg object at the hand, "
        "taken by the partner at 2.5 s; shoulder and elbow move, the wrist barely does",
    ),
    "sawing": Entry(
        SAW_DURATION_S,
        "Sec. 4.3: collaborative sawing; fixed reference posture, zero reference velocity, "
        f"the partner's push-pull force along the saw ({len(SAW_STROKES_N)} strokes of "
        f"{SAW_PERIOD_S:g} s, peaks {', '.join(f'{f:g}' for f in SAW_STROKES_N)} N)",
    ),
}
