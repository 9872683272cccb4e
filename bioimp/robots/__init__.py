"""Robot models: the built-in Baxter left arm and user MJCF files.

A model bioimp can control is a chain of hinge joints with one motor actuator per joint, in joint
order, with unit gear: then the controller's joint torque tau_c (paper Eq. 8) is the actuator's
control directly. `load` checks this and says what is missing.
"""

from __future__ import annotations

import hashlib
import os
from importlib import resources

import mujoco
import numpy as np

from bioimp.errors import BioimpError

BUILTIN = {"baxter_left": "baxter_left.xml"}
END_EFFECTOR_SITE = "end_effector"


def _builtin_path(name: str) -> str:
    return str(resources.files(__package__).joinpath(BUILTIN[name]))


def source_file(name_or_path: str | os.PathLike) -> str:
    """The MJCF file a robot is read from: the package's file for a built-in, else the path."""
    key = os.fspath(name_or_path)
    return _builtin_path(key) if key in BUILTIN else os.path.abspath(key)


def load(
    name_or_path: str | os.PathLike = "baxter_left", *, s1_effort: float | None = None
):
    """Load a robot as an `mujoco.MjModel`.

    Args:
      name_or_path: a built-in name (``"baxter_left"``) or the path of an MJCF file whose joints are
        hinges, each driven by one motor actuator (unit gear), actuators in joint order.
      s1_effort: Baxter only: S1's torque limit in N m. ``None`` keeps the URDF's 100 N m; the 1.2.0
        xacro says 50 N m, which cannot hold the arm near full horizontal extension (53 N m of gravity).

    Returns:
      The compiled model.

    Raises:
      BioimpError: unknown name, missing or unparsable file, or a model bioimp cannot control.
    """
    key = os.fspath(name_or_path)
    if key in BUILTIN:
        model = mujoco.MjModel.from_xml_path(_builtin_path(key))
    else:
        if s1_effort is not None:
            raise BioimpError(
                "s1_effort: only the built-in Baxter arm has an S1 joint to set"
            )
        if not os.path.isfile(key):
            raise BioimpError(
                f"robot: {key!r} is neither a built-in robot ({', '.join(sorted(BUILTIN))}) "
                "nor an existing MJCF file"
            )
        try:
            model = mujoco.MjModel.from_xml_path(key)
        except ValueError as err:  # MuJoCo's parse and compile errors
            raise BioimpError(
                f"robot: {key!r} could not be compiled by MuJoCo: {err}"
            ) from err
    check_controllable(model, source=key)
    if s1_effort is not None:
        if not np.isfinite(s1_effort) or s1_effort <= 0:
            raise BioimpError(
                f"s1_effort: must be a positive torque in N m, got {s1_effort!r}"
            )
        i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, "S1")
        model.actuator_ctrlrange[i] = (-s1_effort, s1_effort)
    return model


def check_controllable(model: mujoco.MjModel, source: str = "model") -> None:
    """Raise `BioimpError` unless every joint is a hinge with its own unit-gear motor, in order."""
    if model.njnt == 0:
        raise BioimpError(
            f"robot: {source} has no joints; bioimp needs hinge joints with motors"
        )
    kinds = model.jnt_type
    if np.any(kinds != mujoco.mjtJoint.mjJNT_HINGE):
        bad = [
            joint_names(model)[i]
            for i in np.flatnonzero(kinds != mujoco.mjtJoint.mjJNT_HINGE)
        ]
        raise BioimpError(
            f"robot: {source} has non-hinge joints {bad}; only hinge joints are supported"
        )
    if model.nu == 0:
        raise BioimpError(
            f"robot: {source} has no actuators; add one <motor> per hinge joint"
        )
    if model.nu != model.njnt:
        raise BioimpError(
            f"robot: {source} has {model.njnt} joints but {model.nu} actuators; bioimp needs one "
            "motor per joint"
        )
    for i in range(model.nu):
        if (
            model.actuator_trntype[i] != mujoco.mjtTrn.mjTRN_JOINT
            or model.actuator_trnid[i, 0] != i
        ):
            raise BioimpError(
                f"robot: {source} actuator {i} must drive joint {i} ({joint_names(model)[i]}) directly"
            )
        plain = (
            model.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_NONE
            and model.actuator_gaintype[i] == mujoco.mjtGain.mjGAIN_FIXED
            and np.isclose(model.actuator_gainprm[i, 0], 1.0)
            and model.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_NONE
            and np.isclose(model.actuator_gear[i, 0], 1.0)
        )
        if not plain:
            raise BioimpError(
                f"robot: {source} actuator {i} must be a plain <motor> with gear 1 "
                "(its control is the joint torque in N m)"
            )


def content_sha256(model: mujoco.MjModel) -> str:
    """SHA-256 of every field of ``model``, as MuJoCo saves it (`mujoco.mj_saveModel`): two
    models with the same digest simulate alike, and an edit in place changes it."""
    blob = np.zeros(mujoco.mj_sizeModel(model), np.uint8)
    mujoco.mj_saveModel(model, None, blob)
    return hashlib.sha256(blob.tobytes()).hexdigest()


def joint_names(model: mujoco.MjModel) -> list[str]:
    """The joint names, in joint order (``"joint<i>"`` where a joint has no name)."""
    names = []
    for i in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i)
        names.append(name or f"joint{i}")
    return names


def body_names(model: mujoco.MjModel) -> list[str]:
    """The model's bodies in order, the world (body 0) first."""
    return [
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, i) or f"body{i}"
        for i in range(model.nbody)
    ]


def end_effector_site(model: mujoco.MjModel) -> int | None:
    """The id of the site named ``end_effector``, else of the last site, else None."""
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, END_EFFECTOR_SITE)
    if i >= 0:
        return i
    return model.nsite - 1 if model.nsite else None


def torque_limits(model: mujoco.MjModel) -> np.ndarray:
    """(n_joints, 2) lower and upper joint torque in N m; +-inf where a motor is unlimited."""
    limits = np.array(model.actuator_ctrlrange, dtype=float)
    limited = np.asarray(model.actuator_ctrllimited, dtype=bool)
    limits[~limited] = (-np.inf, np.inf)
    return limits
