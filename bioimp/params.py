"""Named parameters of a run: the one vocabulary of sweep axes (and of fit and sensitivity specs).

A parameter name is one of::

    pi, delta, a, b, gamma, mu            a scalar gain of the law (`bioimp.adaptation`)
    alpha, beta, k_min, k_max,            a per-joint gain, every joint at once
      k_init, u_init
    beta.W2                               one joint of a per-joint gain
    beta.scale                            a factor on the base value (the task's gains with
                                          overrides), per-joint or scalar
    task.goal_offset, task.goal_offset.E1 rad added to every joint's (one joint's) DMP goal
    task.tau                              the DMP's temporal constant (Eq. 3), s
    task.force_scale                      a factor on the task's external force
    task.payload_mass                     kg held at the end effector (its weight, a wrench)
    model.mass_scale, model.mass_scale.<body>   the simulated arm's plant (the controller keeps
    model.damping, model.damping.<joint>        compensating with the nominal model,
    model.armature, model.armature.<joint>      `bioimp.sim.plant_params`): a factor on every
    model.friction, model.friction.<joint>      body's (one body's) mass and inertia; joint
    model.payload_mass                          damping N m s/rad, armature kg m^2, smooth
                                                Coulomb friction N m; kg added at the end
                                                effector's body (mass and inertia)

``model.payload_mass`` is in the plant for the whole run; ``task.payload_mass`` is the task's
held object, a weight released where the task releases it. Both may be set: their weights add.

This module owns the grammar (`parse`), each parameter's valid values (`Param.bound`) and natural
scale (log for positive gains), and how a batch of values becomes the effective gain fields of a
batch of configurations (`gain_fields`), checked with the law's rules (`find_invalid`) and read
back per joint (`effective_columns`). Task conditions become per-configuration goals, taus and
force-profile weights in `bioimp.sweep.plan`.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from bioimp import adaptation
from bioimp.errors import BioimpError

SCALAR_GAINS = adaptation.SCALAR_FIELDS
JOINT_GAINS = adaptation.JOINT_FIELDS
GAINS = SCALAR_GAINS + JOINT_GAINS
CONDITIONS = ("goal_offset", "tau", "force_scale", "payload_mass")
# What a task condition's values may be: tau > 0 (Eq. 3), a mass >= 0 kg.
# The plant's parameters (`bioimp.sim.plant_params`): what each is and may be.
MODEL_FIELDS = (
    "mass_scale",
    "damping",
    "armature",
    "friction",
    "payload_mass",
    "com_offset",
)
# The upper ends are far beyond an arm of this class (Baxter's links weigh at most 5.7 kg, its
# joints' damping is 0.7 N m s/rad, armature 0.03 kg m^2, payload 2.3 kg) and still inside what
# float32 resolves next to the nominal compensation: beyond them a run measures rounding and
# torque saturation, not the controller, so such a value is refused rather than scored.
MODEL_BOUNDS = {
    "mass_scale": adaptation.Bound(0.0, 100.0, lo_open=True),
    "damping": adaptation.Bound(0.0, 1000.0),  # N m s/rad
    "armature": adaptation.Bound(0.0, 10.0),  # kg m^2
    "friction": adaptation.Bound(0.0, 1000.0),  # N m
    "payload_mass": adaptation.Bound(0.0, 100.0),  # kg
    "com_offset": adaptation.Bound(-1.0, 1.0),  # m, in the end effector body's frame
}
MODEL_BOUND_REASON = (
    "(plant parameters are bounded far beyond an arm of this class, where float32 still "
    "resolves the run; a larger one would measure rounding, not the controller)"
)
MODEL_PER_JOINT = ("damping", "armature", "friction")
COM_AXES = ("x", "y", "z")  # model.com_offset.<axis>: in the end effector body's frame
CONDITION_BOUNDS = {
    "goal_offset": adaptation.Bound(),
    "tau": adaptation.Bound(0.0, lo_open=True),
    "force_scale": adaptation.Bound(),
    "payload_mass": adaptation.Bound(0.0, 100.0),  # kg, as the plant's payload
}
FACTOR_BOUND = adaptation.Bound(0.0)  # a `.scale` factor
# Gains whose valid values are all positive, and so vary naturally on a log scale.
LOG_SCALE = ("pi", "alpha", "beta", "a", "b", "gamma", "k_max")


@dataclasses.dataclass(frozen=True)
class Param:
    """One named parameter (see the module docstring).

    Attributes:
      name: as written, e.g. ``"beta.W2"``.
      kind: ``"gain"``, ``"condition"`` or ``"model"`` (the plant).
      target: the gain field, the task condition or the plant parameter.
      joint: a joint name (a body name for ``model.mass_scale.<body>``), or None for all
        joints or bodies (or a scalar).
      factor: True for ``<gain>.scale``.
    """

    name: str
    kind: str
    target: str
    joint: str | None = None
    factor: bool = False

    @property
    def bound(self) -> adaptation.Bound:
        """The values this parameter may take."""
        if self.kind == "condition":
            return CONDITION_BOUNDS[self.target]
        if self.kind == "model":
            return MODEL_BOUNDS[self.target]
        return FACTOR_BOUND if self.factor else adaptation.BOUNDS[self.target]

    @property
    def natural_scale(self) -> str:
        """``"log"`` for factors and positive gains, else ``"linear"``."""
        if self.kind == "gain" and (self.factor or self.target in LOG_SCALE):
            return "log"
        if self.kind == "model" and self.target == "mass_scale":
            return "log"
        return "linear"

    def check(self, values, where: str) -> None:
        """Raise naming ``where`` if a value is outside `bound`."""
        why = f" {MODEL_BOUND_REASON}" if self.kind == "model" else ""
        for v in np.ravel(np.asarray(values, float)):
            if not self.bound.holds(v):
                raise BioimpError(
                    f"{where}: {v:g} is not allowed; the values must "
                    f"{self.bound.describe()}{why}"
                )


def parse(name: str, joint_names, where: str | None = None, body_names=()) -> Param:
    """The `Param` of a name; ``where`` (default ``name``) starts every error message;
    ``body_names`` are the robot's bodies (for ``model.mass_scale.<body>``)."""
    where = where or name
    if not isinstance(name, str) or not name:
        raise BioimpError(f"{where}: a parameter name must be a non-empty string")
    parts = name.split(".")
    if parts[0] == "model":
        return _model_param(name, parts, joint_names, body_names, where)
    if parts[0] == "task":
        if len(parts) < 2 or parts[1] not in CONDITIONS:
            raise BioimpError(
                f"{where}: unknown task condition; one of "
                + ", ".join(f"task.{c}" for c in CONDITIONS)
            )
        joint = None
        if len(parts) == 3 and parts[1] == "goal_offset":
            joint = _joint(parts[2], joint_names, where)
        elif len(parts) != 2:
            raise BioimpError(
                f"{where}: only task.goal_offset takes a joint (task.goal_offset.W2)"
            )
        return Param(name, "condition", parts[1], joint)
    target = parts[0]
    if target not in GAINS:
        raise BioimpError(
            f"{where}: {target!r} is not a gain; one of {', '.join(GAINS)}, "
            "task.<condition> or model.<plant parameter>"
        )
    if len(parts) == 1:
        return Param(name, "gain", target)
    if len(parts) > 2:
        raise BioimpError(f"{where}: too many parts; e.g. beta.W2 or beta.scale")
    if parts[1] == "scale":
        return Param(name, "gain", target, factor=True)
    if target not in JOINT_GAINS:
        raise BioimpError(
            f"{where}: {target} is a scalar gain; only {target}.scale can qualify it"
        )
    return Param(name, "gain", target, _joint(parts[1], joint_names, where))


def _model_param(name, parts, joint_names, body_names, where) -> Param:
    if len(parts) < 2 or parts[1] not in MODEL_FIELDS:
        raise BioimpError(
            f"{where}: unknown plant parameter; one of "
            + ", ".join(f"model.{f}" for f in MODEL_FIELDS)
        )
    field = parts[1]
    if field == "com_offset":
        if len(parts) != 3 or parts[2] not in COM_AXES:
            raise BioimpError(
                f"{where}: model.com_offset takes one axis of the end effector body's frame: "
                + ", ".join(f"model.com_offset.{a}" for a in COM_AXES)
            )
        return Param(name, "model", field, parts[2])
    if len(parts) == 2:
        return Param(name, "model", field)
    if len(parts) > 3 or field == "payload_mass":
        raise BioimpError(
            f"{where}: model.{field} takes "
            + (
                "no qualifier"
                if field == "payload_mass"
                else "one joint (model.damping.W2) or body (model.mass_scale.left_hand)"
            )
        )
    if field == "mass_scale":
        bodies = [b for b in body_names[1:]]  # the world has no mass
        if parts[2] not in bodies:
            raise BioimpError(
                f"{where}: unknown body {parts[2]!r}; the robot's bodies are "
                f"{', '.join(bodies)}"
            )
        return Param(name, "model", field, parts[2])
    return Param(name, "model", field, _joint(parts[2], joint_names, where))


def _sets_same(a: Param, b: Param) -> bool:
    """True if ``a`` and ``b`` both set one value (a gain, a joint's gain, a plant parameter),
    so that only one of them can be simulated. Factors (``<gain>.scale``, ``model.mass_scale``)
    multiply what is set and goal offsets add, so those compose."""
    if (a.kind, a.target) != (b.kind, b.target) or a.factor or b.factor:
        return False
    if (a.kind, a.target) in (("condition", "goal_offset"), ("model", "mass_scale")):
        return False
    return a.joint is None or b.joint is None or a.joint == b.joint


def refuse_overlaps(named, fixed=()) -> None:
    """Raise naming both entries if two of ``named`` set the same value, or one of them sets
    for every joint a gain that ``fixed`` (the [fixed] table's names) already sets.

    Args:
      named: ``(where, Param)`` pairs in the order written, e.g. ``("axes.beta", param)``.
      fixed: gain names of the spec's [fixed] table.
    """
    named = list(named)
    for i, (where, p) in enumerate(named):
        for other, q in named[:i]:
            if _sets_same(p, q):
                joint = p.joint or q.joint
                what = f"{p.target} of joint {joint}" if joint else p.target
                hint = (
                    f" ({p.target}.scale would scale every joint's instead)"
                    if p.target in JOINT_GAINS
                    else ""
                )
                raise BioimpError(
                    f"{where}: sets {what}, which {other} sets too; only one value can be "
                    f"simulated, so drop one{hint}"
                )
        if p.kind == "gain" and not p.factor and p.joint is None and p.target in fixed:
            raise BioimpError(
                f"{where}: replaces fixed.{p.target} in every configuration, so the fixed "
                "value would be unused; drop one"
            )


def plant_inputs(params, values: dict, model, xp=np) -> dict:
    """Keyword arguments of `bioimp.sim.plant_params` for a batch of configurations.

    Args:
      params: the `Param` s varied; only ``model`` ones are used.
      values: param name -> (c,) values.
      model: the nominal robot (its joints, bodies, damping and armature).
      xp: ``numpy`` (sweeps) or ``jax.numpy`` (differentiable in ``values``).

    Returns:
      {} when no plant parameter is varied, else ``mass_scale`` (c, nbody), ``damping``,
      ``armature``, ``friction`` (c, n), ``payload_mass`` (c,) and ``com_offset`` (c, 3), each
      only where varied.
    """
    from bioimp import robots

    joint_names, body_names = robots.joint_names(model), robots.body_names(model)
    defaults = {"damping": model.dof_damping, "armature": model.dof_armature}
    plant = [p for p in params if p.kind == "model"]
    if not plant:
        return {}
    c = len(values[plant[0].name])
    n, nbody = len(joint_names), len(body_names)
    dtype = float if xp is np else values[plant[0].name].dtype
    out = {}
    for p in plant:
        v = xp.asarray(values[p.name], dtype)
        if p.target == "payload_mass":
            out["payload_mass"] = v
            continue
        if p.target == "com_offset":
            axis = np.asarray(COM_AXES) == p.joint
            offset = out.get("com_offset", xp.zeros((c, 3), dtype))
            out["com_offset"] = xp.where(axis, v[:, None], offset)
            continue
        names = body_names if p.target == "mass_scale" else joint_names
        one = (
            np.ones(len(names), bool)
            if p.joint is None
            else np.asarray(names) == p.joint
        )
        if p.target == "mass_scale":
            scale = out.get("mass_scale", xp.ones((c, nbody), dtype))
            out["mass_scale"] = scale * xp.where(one, v[:, None], 1.0)
        else:
            base = np.asarray(defaults.get(p.target, np.zeros(n)), float)
            field = out.get(p.target, xp.broadcast_to(xp.asarray(base, dtype), (c, n)))
            out[p.target] = xp.where(one, v[:, None], field)
    return out


def _joint(joint: str, joint_names, where: str) -> str:
    if joint not in joint_names:
        raise BioimpError(
            f"{where}: unknown joint {joint!r}; the robot's joints are "
            f"{', '.join(joint_names)}"
        )
    return joint


def gain_fields(
    base: dict, base_gains: adaptation.Gains, params, values: dict, joint_names, xp=np
) -> dict:
    """The effective gain fields of a batch of configurations, batch first, unchecked.

    Args:
      base: the gains every configuration starts from (keyword arguments of
        `bioimp.adaptation.make`: the task's gains with overrides).
      base_gains: ``base`` built (`adaptation.make`), for the defaults ``base`` leaves out.
      params: the `Param` s being varied; conditions among them are skipped.
      values: param name -> (c,) values.
      joint_names: the robot's joints, in order.
      xp: ``numpy`` (sweeps) or ``jax.numpy`` (fits: differentiable in ``values``).

    Returns:
      Field name -> (c,) or (c, n) arrays: ``base``, then the params in order, factors last,
      then `adaptation.make`'s defaults (k_init = K_min, also a varied K_min; gamma = a).
    """
    c = len(next(iter(values.values()))) if values else 1
    n = len(joint_names)
    shape = lambda name: (c, n) if name in JOINT_GAINS else (c,)
    dtype = next(iter(values.values())).dtype if values and xp is not np else float
    fields = {
        name: xp.broadcast_to(xp.asarray(base[name], dtype), shape(name))
        for name in GAINS
        if name in base
    }
    gains = [p for p in params if p.kind == "gain"]
    # factors act last; k_init after K_min, whose (varied) value is k_init's default
    for p in sorted(gains, key=lambda p: (p.factor, p.target == "k_init")):
        v = xp.asarray(values[p.name], dtype)
        if p.target == "k_init" and "k_init" not in fields:
            fields["k_init"] = fields["k_min"]
        elif p.target not in fields:  # a default of `adaptation.make` (u_init = 0, ...)
            default = xp.asarray(getattr(base_gains, p.target), dtype)
            fields[p.target] = xp.broadcast_to(default, shape(p.target))
        field = fields[p.target]
        if p.factor:
            fields[p.target] = field * (v[:, None] if field.ndim == 2 else v)
        elif p.joint is not None:
            one = np.arange(n) == list(joint_names).index(p.joint)
            fields[p.target] = xp.where(one, v[:, None], field)
        elif p.target in JOINT_GAINS:
            fields[p.target] = xp.broadcast_to(v[:, None], field.shape)
        else:
            fields[p.target] = xp.broadcast_to(v, field.shape)
    if "k_init" not in fields:
        fields["k_init"] = fields["k_min"]  # K starts at K_min
    if "gamma" not in fields:
        fields["gamma"] = fields["a"]  # `adaptation.make`'s default: gamma = a
    if "mu" not in fields:
        fields["mu"] = xp.full(c, adaptation.DEFAULT_MU, dtype)
    if "u_init" not in fields:
        fields["u_init"] = xp.zeros((c, n), dtype)
    return {k: (np.array(v) if xp is np else v) for k, v in fields.items()}


def first_invalid(fields: dict, params, values: dict, joint_names, offset: int = 0):
    """None, or the message for the first configuration whose effective gains break the law's
    rules (`adaptation.find_invalid`), naming the params that feed the broken field.

    ``offset`` is added to the configuration's index in the message (its config id).
    """
    problem = adaptation.find_invalid(fields)
    if problem is None:
        return None
    field, index, rule = problem
    config = int(index[0])
    joint = f" for joint {joint_names[index[1]]}" if len(index) > 1 else ""
    related = {field, "k_min", "k_max"} if field in ("k_min", "k_init") else {field}
    fed = [p for p in params if p.kind == "gain" and p.target in related]
    where = ", ".join(f"axes.{p.name}" for p in fed) or "fixed"
    shown = ", ".join(f"{p.name} = {values[p.name][config]:g}" for p in fed)
    return (
        f"{where}: configuration {config + offset} ({shown}) gives {field} = "
        f"{fields[field][index]:g}{joint}, but {field} must {rule}"
    )


def effective_columns(fields: dict, params, joint_names) -> dict:
    """``gains.<field>`` / ``gains.<field>.<joint>`` -> (c,) values actually simulated, for
    every gain field a param varies (a swept ``beta.scale`` shows as the resulting ``beta``)."""
    out = {}
    for target in dict.fromkeys(p.target for p in params if p.kind == "gain"):
        value = fields[target]
        if value.ndim == 1:
            out[f"gains.{target}"] = value
        else:
            for j, joint in enumerate(joint_names):
                out[f"gains.{target}.{joint}"] = value[:, j]
    return out
