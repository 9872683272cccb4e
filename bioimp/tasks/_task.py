"""`Task`: everything a reproduction needs besides the gains being tried.

A task bundles the robot, the motion to reproduce (a demonstration for the DMP of stage 1, or a
fixed posture), its duration and control rate, the DMP settings, the interaction with the world
(an external wrench at the end effector and a payload that may be released), and the published gain
set. Data flow one way: a task makes a model, a reference and a wrench; `bioimp.simulate` runs them.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bioimp import _checks, adaptation, dmp, robots
from bioimp.errors import BioimpError

GRAVITY = 9.81  # m/s^2
DEFAULT_RATE_HZ = 2000.0  # Sec. 4: torque control at 2000 Hz in all experiments


@dataclasses.dataclass(frozen=True)
class DMPSettings:
    """Stage-1 settings (Eqs. 1-6). The paper gives tau = 1, alpha_s = 1, k = 100 (Sec. 4.1, reused
    in Sec. 4.2) but not N, the number of basis functions; each task states its own."""

    n_basis: int = 100
    k: float = 100.0
    alpha_s: float = 1.0
    tau: float = 1.0

    def __post_init__(self):
        n = self.n_basis
        if not (_checks.is_number(n) and np.isfinite(n) and int(n) == n and n >= 2):
            raise BioimpError(f"dmp.n_basis: must be an integer >= 2, got {n!r}")
        for name in ("k", "alpha_s", "tau"):
            value = getattr(self, name)
            if not (_checks.is_number(value) and np.isfinite(value) and value > 0):
                raise BioimpError(
                    f"dmp.{name}: must be a positive number, got {value!r}"
                )


@dataclasses.dataclass(frozen=True)
class Payload:
    """An object held at the end effector, modelled by its weight m g (world -z) acting there.

    ``release`` is the instant (s) the partner takes it (None: held throughout); its weight ramps to
    zero over ``ramp`` seconds from then, the partner's hand taking the load. The object's inertia
    is neglected: for the slow hand-over movements its m a is a few per cent of m g.
    """

    mass: float
    release: float | None = None
    ramp: float = 0.1

    def __post_init__(self):
        if not (np.isfinite(self.mass) and self.mass >= 0):
            raise BioimpError(f"payload.mass: must be >= 0 kg, got {self.mass!r}")
        if self.release is not None and not self.release >= 0:
            raise BioimpError(f"payload.release: must be >= 0 s, got {self.release!r}")
        if not self.ramp > 0:
            raise BioimpError(f"payload.ramp: must be > 0 s, got {self.ramp!r}")

    def weight(self, t: np.ndarray, mass: float | None = None) -> np.ndarray:
        """(T, 6) world-frame wrench of the payload at times ``t`` (s)."""
        m = self.mass if mass is None else mass
        held = np.ones_like(t)
        if self.release is not None:
            held = np.clip(1.0 - (t - self.release) / self.ramp, 0.0, 1.0)
        out = np.zeros((len(t), 6))
        out[:, 2] = -m * GRAVITY * held
        return out


@dataclasses.dataclass(frozen=True, eq=False)
class Task:
    """A movement to reproduce with the biomimetic controller.

    Attributes:
      name, description: for listings and outputs.
      robot: a built-in robot name or an MJCF path (`bioimp.robots.load`).
      duration: reproduction time, s.
      control_rate: Hz; the model's timestep is set to its inverse.
      demonstration: (T, n) joint angles (rad) sampled at ``control_rate``, fitted by a DMP; or None.
      posture: (n,) fixed reference posture with zero reference velocity (Sec. 4.3); or None.
      dmp: stage-1 settings for a demonstration.
      force: (n_steps, 6) world-frame wrench (N, N m) at the end-effector site, or None.
      payload: a held object (`Payload`), or None.
      gains: keyword arguments of `bioimp.adaptation.make` (the published set for built-ins).
      source: where the task comes from (a paper section or a task file).
      inputs: (role, path) of the files the task was read from besides the robot's MJCF (the
        task file, its demonstration and force files; a built-in's shipped demonstration).
    """

    name: str
    description: str
    robot: str
    duration: float
    gains: dict
    demonstration: np.ndarray | None = None
    posture: np.ndarray | None = None
    control_rate: float = DEFAULT_RATE_HZ
    dmp: DMPSettings = DMPSettings()
    force: np.ndarray | None = None
    payload: Payload | None = None
    source: str = ""
    inputs: tuple[tuple[str, str], ...] = ()

    def __post_init__(self):
        if (self.demonstration is None) == (self.posture is None):
            raise BioimpError(
                f"task {self.name!r}: give exactly one of a demonstration or a fixed posture"
            )
        if not (np.isfinite(self.duration) and self.duration > 0):
            raise BioimpError(f"duration: must be positive (s), got {self.duration!r}")
        if not (np.isfinite(self.control_rate) and self.control_rate > 0):
            raise BioimpError(
                f"control_rate: must be positive (Hz), got {self.control_rate!r}"
            )
        if self.force is not None and np.shape(self.force) != (self.n_steps, 6):
            raise BioimpError(
                f"force: expected ({self.n_steps}, 6) samples at the control rate, "
                f"got {np.shape(self.force)}"
            )

    @property
    def dt(self) -> float:
        return 1.0 / self.control_rate

    @property
    def n_steps(self) -> int:
        return round(self.duration * self.control_rate)

    @property
    def times(self) -> np.ndarray:
        """(n_steps,) control instants, s."""
        return np.arange(self.n_steps) * self.dt

    def model(self):
        """The robot, at the task's control rate, checked against the task's joint values."""
        model = robots.load(self.robot)
        model.opt.timestep = self.dt
        self._check_joints(model)
        return model

    def _check_joints(self, model) -> None:
        names = robots.joint_names(model)
        values = self.posture if self.posture is not None else self.demonstration
        what = "posture" if self.posture is not None else "demonstration"
        n = np.shape(values)[-1]
        if n != model.nu:
            raise BioimpError(
                f"{what}: has {n} joint columns but robot {self.robot!r} has {model.nu} "
                f"joints ({', '.join(names)})"
            )
        check_in_limits(np.atleast_2d(values), model, what, self.dt)

    def input_files(self) -> dict[str, str]:
        """Role -> path of every file this task's numbers depend on, the robot's MJCF included."""
        return {"robot": robots.source_file(self.robot), **dict(self.inputs)}

    def reference(self, model=None):
        """The reference the controller tracks: a fitted `bioimp.dmp.DMPParams` or the posture."""
        if self.posture is not None:
            return np.asarray(self.posture, float)
        s = self.dmp
        return dmp.fit(
            self.demonstration,
            self.dt,
            n_basis=s.n_basis,
            k=s.k,
            alpha_s=s.alpha_s,
            tau=s.tau,
        )

    def wrench_profiles(self, n_steps: int | None = None, payload: bool = False):
        """The external wrench as weighted profiles: ``(profiles, conditions, weights)``.

        ``profiles`` are (n_steps, 6) world-frame wrenches: the task's force (zero beyond its
        end), then the weight of the payload at 1 kg (also with ``payload`` where the task holds
        none, released as a task without one never is); ``conditions`` names what weights each
        (``"force_scale"``, ``"payload_mass"``) and ``weights`` the task's own weights (1, its
        payload's mass). The wrench is sum_k weights[k] profiles[k].
        """
        n = self.n_steps if n_steps is None else n_steps
        profiles, conditions, weights = [], [], []
        if self.force is not None:
            force = np.zeros((n, 6))
            m = min(n, len(self.force))
            force[:m] = np.asarray(self.force)[:m]
            profiles.append(force)
            conditions.append("force_scale")
            weights.append(1.0)
        if self.payload is not None or payload:
            held = self.payload or Payload(mass=0.0)
            profiles.append(held.weight(np.arange(n) * self.dt, mass=1.0))
            conditions.append("payload_mass")
            weights.append(held.mass)
        return profiles, conditions, weights

    def wrench(self, force_scale: float = 1.0, payload_mass: float | None = None):
        """(n_steps, 6) external wrench: the task's force times ``force_scale`` plus the payload's
        weight (``payload_mass`` overrides its mass), or None when the task has neither."""
        if not (_checks.is_number(force_scale) and np.isfinite(force_scale)):
            raise BioimpError(
                f"force_scale: must be a finite number, got {force_scale!r}"
            )
        if payload_mass is not None and not (
            _checks.is_number(payload_mass)
            and np.isfinite(payload_mass)
            and payload_mass >= 0
        ):
            raise BioimpError(
                f"payload_mass: must be a finite number >= 0 kg, got {payload_mass!r}"
            )
        profiles, conditions, weights = self.wrench_profiles(
            payload=payload_mass is not None
        )
        if not profiles:
            return None
        given = {"force_scale": force_scale, "payload_mass": payload_mass}
        total = np.zeros((self.n_steps, 6))
        for profile, name, weight in zip(profiles, conditions, weights, strict=True):
            total += (weight if given[name] is None else given[name]) * profile
        return total

    def make_gains(self, n_joints: int = 7, **overrides) -> adaptation.Gains:
        """The task's gain set as `bioimp.adaptation.Gains`, with ``overrides`` on top."""
        return adaptation.make(n_joints, **{**self.gains, **overrides})

    def settings(self) -> dict:
        """The task as plain JSON values (for the metadata beside every output)."""
        return {
            "name": self.name,
            "description": self.description,
            "source": self.source,
            "robot": self.robot,
            "duration_s": self.duration,
            "control_rate_hz": self.control_rate,
            "n_steps": self.n_steps,
            "reference": "dmp" if self.demonstration is not None else "posture",
            "posture": None if self.posture is None else list(map(float, self.posture)),
            "dmp": dataclasses.asdict(self.dmp)
            if self.demonstration is not None
            else None,
            "force": self.force is not None,
            "payload": None
            if self.payload is None
            else dataclasses.asdict(self.payload),
            "gains": {k: _plain(v) for k, v in self.gains.items()},
        }


def _plain(value):
    arr = np.asarray(value, float)
    return arr.item() if arr.ndim == 0 else arr.tolist()


def check_in_limits(values: np.ndarray, model, what: str, dt: float) -> None:
    """Raise naming the first joint and sample of ``values`` (T, n) outside the model's range."""
    if not np.all(np.isfinite(values)):
        row, col = np.argwhere(~np.isfinite(values))[0]
        raise BioimpError(f"{what}: non-finite value at sample {row}, column {col}")
    names = robots.joint_names(model)
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    limited = np.asarray(model.jnt_limited, bool)
    bad = ((values < lo) | (values > hi)) & limited
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise BioimpError(
            f"{what}: joint {names[col]} is {values[row, col]:.4f} rad at t = {row * dt:.3f} s, "
            f"outside its range [{lo[col]:.4f}, {hi[col]:.4f}]"
        )
