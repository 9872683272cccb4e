"""The simulated plant when it differs from the model the controller compensates with.

The controller's dynamics compensation (Sec. 3.2, Eq. 7: the arm's "known dynamics") is always
computed from the nominal model, the robot as given, at the measured state. `PlantParams` are the
physical parameters of the arm that is actually simulated, one set per configuration:

- ``body_mass`` (nbody,), kg, and ``body_inertia`` (nbody, 3), kg m^2 (principal moments);
- ``dof_damping`` and ``dof_armature`` (nv,): joint damping, N m s/rad, and rotor inertia, kg m^2
  (the damping integrated implicitly, as MuJoCo's Euler does);
- ``body_ipos`` (nbody, 3), m: where each body's centre of mass sits in its own frame;
- ``friction`` (nv,), N m: Coulomb friction at the joints in a smooth form,
  ``-friction * tanh(qvel / FRICTION_VELOCITY)``, applied at the start of each step. MuJoCo's own
  friction loss is a constraint (its iterative solver, which reverse mode cannot differentiate),
  so the smooth form is what both backends simulate.

`plant_params` builds them from the perturbations sweeps name (``model.*`` parameters,
`bioimp.params`). A scale on a body's mass scales its inertia with it (the same shape, denser);
a payload is a point mass at the end effector's body's centre of mass, so it adds mass and leaves
that body's inertia about its centre of mass as it was; ``com_offset`` moves that centre of mass
(with the payload on it) in the body's frame, its mass and its inertia about it unchanged (a load
held off-centre). The kinematics (link lengths, joint axes) are the nominal model's: the plant
and the controller agree on where the arm is, and differ in what moving it takes.
"""

from __future__ import annotations

import dataclasses
import operator

import jax
import numpy as np

from bioimp import robots
from bioimp.errors import BioimpError

# rad/s: the joint speed at which the smooth Coulomb friction reaches tanh(1) = 76 % of its
# magnitude. Below it the friction acts as a viscous term of slope friction / FRICTION_VELOCITY,
# which the explicit 2000 Hz step keeps stable for friction up to a few N m on Baxter's wrist.
FRICTION_VELOCITY = 0.1
FIELDS = (
    "body_mass",
    "body_inertia",
    "body_ipos",
    "dof_damping",
    "dof_armature",
    "friction",
)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PlantParams:
    """The simulated arm's parameters; any leading batch axes are one plant per configuration
    (see the module docstring for the fields)."""

    body_mass: jax.Array
    body_inertia: jax.Array
    body_ipos: jax.Array
    dof_damping: jax.Array
    dof_armature: jax.Array
    friction: jax.Array

    @property
    def batch_shape(self) -> tuple:
        return tuple(np.shape(self.body_mass)[:-1])


def _batch_shape(value) -> tuple:
    """``value`` as a batch shape: a tuple of sizes >= 1, an int standing for ``(value,)``."""
    shape = (value,) if np.ndim(value) == 0 and not isinstance(value, tuple) else value
    try:
        shape = tuple(operator.index(n) for n in shape)
    except TypeError:
        shape = None
    if shape is None or any(n < 1 for n in shape):
        raise BioimpError(
            f"batch_shape: must be a tuple of sizes >= 1 (or one int), got {value!r}"
        )
    return shape


def nominal(model, batch_shape=(), xp=np, dtype=None) -> PlantParams:
    """The model's own parameters (no friction), broadcast to ``batch_shape``."""
    values = {
        "body_mass": model.body_mass,
        "body_inertia": model.body_inertia,
        "body_ipos": model.body_ipos,
        "dof_damping": model.dof_damping,
        "dof_armature": model.dof_armature,
        "friction": np.zeros(model.nv),
    }
    dtype = dtype or np.float64
    return PlantParams(
        **{
            k: xp.broadcast_to(
                xp.asarray(np.asarray(v, np.float64), dtype),
                tuple(batch_shape) + np.shape(v),
            )
            for k, v in values.items()
        }
    )


def plant_params(
    model,
    batch_shape=(),
    *,
    mass_scale=None,
    damping=None,
    armature=None,
    friction=None,
    payload_mass=None,
    com_offset=None,
    xp=np,
    dtype=None,
) -> PlantParams:
    """The plant's parameters from perturbations of ``model``.

    Args:
      model: the nominal robot.
      batch_shape: the configurations' batch shape.
      mass_scale: factor on every body's mass and inertia: a scalar, (nbody,), or either with
        the batch axes in front (batch or batch + (1,): one factor per configuration).
      damping, armature, friction: the plant's joint damping (N m s/rad), armature (kg m^2) and
        smooth Coulomb friction (N m): a scalar, (nv,), batch, batch + (1,) or batch + (nv,);
        None keeps the model's (no friction). A value whose shape is both the batch shape and
        (nbody,) or (nv,) is refused as ambiguous: give batch + (1,) or batch + (nbody,).
      payload_mass: kg at the end effector body's centre of mass: a scalar or batch-shaped.
      com_offset: m, (3,) or batch + (3,): the end effector body's centre of mass (and the
        payload on it) moved by this in the body's frame.
      xp: ``numpy`` or ``jax.numpy`` (differentiable in the perturbations).
      dtype: the arrays' dtype (default float64).

    Returns:
      `PlantParams` with ``batch_shape`` leading axes.

    Raises:
      BioimpError: a negative or non-finite perturbation, or one of the wrong shape.
    """
    batch_shape = _batch_shape(batch_shape)
    base = nominal(model, batch_shape, xp, dtype)
    dtype = base.body_mass.dtype
    fields = dict(vars(base))
    per_body, per_dof = (model.nbody,), (model.nv,)

    def given(value, name, tail, each=None, lo_open=False, signed=False):
        """``value`` checked; ``each`` ("body", "joint") where ``tail`` is one value per body or
        joint, which batch + (1,) (one per configuration) may stand for."""
        v = xp.asarray(value, dtype)
        allowed = [(), batch_shape]
        if tail:
            allowed = [(), tail, batch_shape, batch_shape + tail]
        if each:
            allowed.insert(3, batch_shape + (1,))
        if tuple(v.shape) not in [tuple(a) for a in allowed]:
            shapes = ", ".join(map(str, dict.fromkeys(map(tuple, allowed))))
            raise BioimpError(
                f"{name}: expected a shape among {shapes}, got {tuple(v.shape)}"
            )
        if each and batch_shape == tail and tuple(v.shape) == tail:
            raise BioimpError(
                f"{name}: shape {tail} is both the batch shape and one value per {each}; give "
                f"{batch_shape + (1,)} for one value per configuration, or "
                f"{batch_shape + tail} for one per {each} and configuration"
            )
        if xp is np or not isinstance(v, jax.core.Tracer):
            arr = np.asarray(v, float)
            bad = ~np.isfinite(arr)
            if not signed:
                bad |= (arr <= 0) if lo_open else (arr < 0)
            if np.any(bad):
                rule = "" if signed else (" and > 0" if lo_open else " and >= 0")
                raise BioimpError(
                    f"{name}: must be finite{rule}, got {arr[bad].flat[0]:g}"
                )
        if tail and v.ndim in (0, len(batch_shape)) and v.shape != tail:
            v = v[..., None]  # a scalar (per configuration) for every body or joint
        return v

    if mass_scale is not None:
        s = given(mass_scale, "mass_scale", per_body, "body", lo_open=True)
        fields["body_mass"] = fields["body_mass"] * s
        fields["body_inertia"] = fields["body_inertia"] * s[..., None]
    for name, value in (
        ("damping", damping),
        ("armature", armature),
        ("friction", friction),
    ):
        if value is not None:
            key = {"damping": "dof_damping", "armature": "dof_armature"}.get(name, name)
            v = given(value, name, per_dof, "joint")
            fields[key] = xp.broadcast_to(v, batch_shape + per_dof)
    for name, value in (("payload_mass", payload_mass), ("com_offset", com_offset)):
        if value is None:
            continue
        site = robots.end_effector_site(model)
        if site is None:
            raise BioimpError(f"{name}: the model has no end-effector site")
        one = xp.asarray(np.arange(model.nbody) == int(model.site_bodyid[site]), dtype)
        if name == "payload_mass":
            m = given(value, name, ())
            fields["body_mass"] = fields["body_mass"] + xp.asarray(m)[..., None] * one
        else:
            v = given(value, name, (3,), signed=True)
            if v.shape[-1:] != (3,):
                raise BioimpError(f"{name}: expected (3,) or batch + (3,) metres")
            fields["body_ipos"] = fields["body_ipos"] + v[..., None, :] * one[:, None]
    return PlantParams(
        **{k: xp.broadcast_to(v, np.shape(getattr(base, k))) for k, v in fields.items()}
    )


def check(plant: PlantParams, model, batch_shape) -> None:
    """Raise naming the field if ``plant`` does not fit ``model`` and the gains' batch."""
    if not isinstance(plant, PlantParams):
        raise BioimpError(
            "plant: must be a bioimp.sim.PlantParams (see sim.plant_params)"
        )
    sizes = {
        "body_mass": (model.nbody,),
        "body_inertia": (model.nbody, 3),
        "body_ipos": (model.nbody, 3),
        "dof_damping": (model.nv,),
        "dof_armature": (model.nv,),
        "friction": (model.nv,),
    }
    for name, tail in sizes.items():
        shape = tuple(np.shape(getattr(plant, name)))
        if shape != tuple(batch_shape) + tail:
            raise BioimpError(
                f"plant.{name}: expected {tuple(batch_shape) + tail} (the gains' batch and "
                f"the model's size), got {shape}"
            )
