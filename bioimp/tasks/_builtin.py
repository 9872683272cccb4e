"""The paper's three experiments (Sec. 4) as built-in tasks, on the built-in Baxter left arm.

No recorded demonstrations are public. `pouring` and `handover` play back synthetic ones shipped as
package data (``data/*.csv``, 100 Hz, made by ``scripts/make_task_demos.py``: chains of minimum-jerk
strokes between poses that follow the paper's description, with a smooth detour on the reach).
`sawing` has no demonstration: the paper holds a fixed posture (Sec. 4.3) while the partner saws.
"""

from __future__ import annotations

from importlib import resources

import numpy as np

from bioimp import adaptation
from bioimp.tasks._catalog import CATALOG, SAW_DURATION_S, SAW_PERIOD_S, SAW_STROKES_N
from bioimp.tasks._signals import read_table, resample
from bioimp.tasks._task import DEFAULT_RATE_HZ, DMPSettings, Payload, Task

DEMO_RATE_HZ = (
    100.0  # the shipped demonstrations' sample rate (Baxter's joint-state stream)
)
BAXTER_JOINTS = ("S0", "S1", "E0", "E1", "W0", "W1", "W2")

# Sec. 4.3: the saw is held in front of the robot; with S0 = E0 = W0 = W2 = 0 the arm's pitch
# joints S1, E1, W1 all act in one vertical plane, the plane of the saw's stroke.
SAW_POSTURE = (
    0.0,
    -0.3,
    0.0,
    1.2,
    0.0,
    0.6,
    0.0,
)  # rad; the end effector 0.61 m out from and 0.51 m below the shoulder
# Horizontal direction of that plane in the world: Baxter's left arm is mounted yawed by 45 deg.
SAW_DIRECTION = (np.sqrt(0.5), np.sqrt(0.5), 0.0)
# The saw hangs from the hand through a mounting module (Sec. 4.3, Fig. 5(e)); its stroke line runs
# this far below the end-effector site, so the partner's force also exerts a moment r x F there.
SAW_LEVER_M = 0.15


def _demo_path(name: str) -> str:
    return str(resources.files("bioimp.tasks").joinpath("data", f"{name}.csv"))


def _demo(name: str) -> np.ndarray:
    values, _ = read_table(
        _demo_path(name), f"{name} demonstration", (7,), BAXTER_JOINTS
    )
    return resample(values, DEMO_RATE_HZ, DEFAULT_RATE_HZ, smooth=True)


def saw_force(
    duration: float = SAW_DURATION_S,
    rate: float = DEFAULT_RATE_HZ,
    strokes=SAW_STROKES_N,
    period: float = SAW_PERIOD_S,
    direction=SAW_DIRECTION,
    lever: float = SAW_LEVER_M,
) -> np.ndarray:
    """(n, 6) world-frame push-pull wrench of the sawing partner: F_k sin(2 pi t / period) along
    ``direction`` in stroke k, with the peak F_k changing from stroke to stroke (Sec. 4.3: "when the
    human partner increases his strength to pull the saw ... while the human partner loosening"). The force acts on the stroke line ``lever`` metres below the end
    effector, so the wrench at the end effector adds the moment (0, 0, -lever) x F."""
    t = np.arange(round(duration * rate)) / rate
    k = np.minimum((t // period).astype(int), len(strokes) - 1)
    magnitude = np.asarray(strokes, float)[k] * np.sin(2 * np.pi * t / period)
    out = np.zeros((len(t), 6))
    out[:, :3] = magnitude[:, None] * np.asarray(direction, float)
    out[:, 3:] = np.cross(np.array([0.0, 0.0, -lever]), out[:, :3])
    return out


def pouring() -> Task:
    return Task(
        name="pouring",
        description=CATALOG["pouring"].description,
        robot="baxter_left",
        duration=CATALOG["pouring"].duration,
        demonstration=_demo("pouring"),
        # Sec. 4.1: tau = 1, alpha_s = 1, k = 100. N is not given; with the centres evenly spaced
        # in s (Sec. 3.1.1), 300 keeps the fit of the late W2 rotation within 0.025 rad.
        dmp=DMPSettings(n_basis=300, k=100.0, alpha_s=1.0, tau=1.0),
        gains=adaptation.PAPER_GAINS["pouring"],
        source="Sec. 4.1",
        inputs=(("demonstration", _demo_path("pouring")),),
    )


def handover() -> Task:
    return Task(
        name="handover",
        description=CATALOG["handover"].description,
        robot="baxter_left",
        duration=CATALOG["handover"].duration,
        demonstration=_demo("handover"),
        dmp=DMPSettings(
            n_basis=100, k=100.0, alpha_s=1.0, tau=1.0
        ),  # Sec. 4.2: as Sec. 4.1
        payload=Payload(mass=0.5, release=2.5, ramp=0.1),
        gains=adaptation.PAPER_GAINS["handover"],
        source="Sec. 4.2",
        inputs=(("demonstration", _demo_path("handover")),),
    )


def sawing() -> Task:
    return Task(
        name="sawing",
        description=CATALOG["sawing"].description,
        robot="baxter_left",
        duration=CATALOG["sawing"].duration,
        posture=np.array(SAW_POSTURE),
        force=saw_force(),
        gains=adaptation.PAPER_GAINS["sawing"],
        source="Sec. 4.3",
    )


BUILTIN = {"pouring": pouring, "handover": handover, "sawing": sawing}
