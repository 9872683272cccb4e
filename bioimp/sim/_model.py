"""The physics model a run steps: the robot without what the closed loop does not use."""

from __future__ import annotations

import copy

import mujoco
import numpy as np


def physics_model(model, joint_limits: str):
    """The model the physics runs: a copy of ``model`` (which is left as it is).

    MuJoCo's automatic reset is off (``mjDSBL_AUTORESET``): by default a simulation whose
    acceleration, velocity or position turns non-finite or huge is reset to ``qpos0`` and goes on,
    so a closed loop that blew up would be scored as the finite run from the reset pose. Off, the
    bad state stays and the loop's divergence check sees it, as MJX (which never resets) does;
    a run that stays sound is stepped identically either way.

    With ``"off"`` the copy has no joint-limit constraints. When nothing is left for MuJoCo's
    constraint pipeline to do (no limits, contacts disabled, no equality constraints, no
    friction loss) it is switched off too (``mjDSBL_CONSTRAINT``): the dynamics are the same and
    the C step is about a tenth cheaper.
    """
    limited = model.jnt_limited.any() and joint_limits == "on"
    no_contact = bool(model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT)
    idle = (
        not limited
        and no_contact
        and model.neq == 0
        and not np.any(model.dof_frictionloss)
        and model.ntendon == 0
    )
    free = copy.deepcopy(model)
    free.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_AUTORESET
    if joint_limits == "off":
        free.jnt_limited[:] = 0
    if idle:
        free.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONSTRAINT
    return free


def joint_range(model) -> np.ndarray:
    """(n, 2) joint range in rad, +-inf for unlimited joints."""
    rng = np.array(model.jnt_range, dtype=float)
    rng[~np.asarray(model.jnt_limited, bool)] = (-np.inf, np.inf)
    return rng
