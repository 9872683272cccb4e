"""Serial-chain rigid-body dynamics written out in JAX: MuJoCo's smooth dynamics of a hinge arm.

The physics of the ``chain`` backend (`bioimp.sim`): for a model that is one path of bodies from
the world, each with no joint or one hinge, without contacts or other constraints, these
functions compute what MuJoCo's ``mj_step`` computes for it with the Euler integrator:

- `kinematics` (``mj_kinematics``): each body's frame is its parent's frame times
  (``body_pos``, ``body_quat``); a hinge turns it about ``jnt_axis`` through the anchor
  ``jnt_pos`` by ``qpos - qpos0``; the end-effector site's pose (`bioimp.robots.end_effector_site`).
- `bias_force` (``mj_rne`` with zero joint acceleration: ``qfrc_bias``), also with gravity alone
  (the compensation of Eq. 7 without the velocity products);
- `mass_matrix` (``mj_crb`` with ``dof_armature``: ``mj_fullM`` of ``qM``);
- `wrench_force` (``mj_applyFT``: an ``xfrc_applied`` row of the end-effector's body, which
  MuJoCo applies at the body's centre of mass, mapped to joint space by J^T, the J^T F of Eq. 7);
- `passive_force` (joint damping, ``-dof_damping * qvel``);
- `euler` (``mj_Euler``: the damping integrated implicitly, ``(M + h D) qacc = qfrc_smooth``,
  then ``qvel += h qacc``, ``qpos += h qvel``);
- `step`: the whole ``mj_step`` of the plain model from these.

Everything is one configuration's computation; callers apply `jax.vmap`, `jax.jit`,
`lax.scan`, `jax.grad` and `jax.jvp`. It is written as scalar arithmetic: 3-vectors and 3x3
rotations are tuples of scalars, the recursion over the links is unrolled in Python over the
static chain, and the model's constant numbers (frames, axes, gravity, timestep) are Python
floats, so a product with a constant 0 or 1 is never formed and the links welded to the world
are computed once, in float64, when the program is traced. Under `jax.vmap` each scalar is a
vector over the configurations and a step is elementwise arithmetic that XLA fuses, with no
small matrix products, gathers or scatters (each of which would be a kernel of its own); in
`step` the mass matrix stays scalars through the unrolled Cholesky solve
(`bioimp.sim._linalg.solve_spd`). Baxter's step is about 3,800 scalar operations. The dtype
follows the inputs (float32 or float64).

The plant's parameters that sweeps vary (`ChainParams`, the fields of
`bioimp.sim.PlantParams` less the friction the loop applies as a joint force) are array inputs:
body masses (kg), principal inertias (kg m^2), centres of mass in the body frames (m), joint
damping (N m s/rad) and armature (kg m^2). The principal axes (``body_iquat``), the frames and
the joints are the model's.

The dynamics are computed in the world frame as MuJoCo's are: spatial motion and force vectors
(angular, linear) about one point ``O`` (the first joint's anchor, fixed in the world; MuJoCo
uses the centre of mass of the root's subtree), each dof's motion axis ``cdof = (a, (x - O) x a)``
for a joint axis ``a`` through anchor ``x``. The sums run in another order than MuJoCo's, so
results agree to float rounding (tests/test_chain_physics.py holds them to 1e-9 relative in
float64, on states and over 10,000-step trajectories).

`from_model` refuses any model outside this, naming the first body or joint (or the option)
that breaks it; limited joints are refused unless MuJoCo's limit (or constraint) flag is off,
so the backend runs the model as ``bioimp.sim._model.physics_model(model, "off")`` makes it. Contacts are exactly absent when ``<flag contact="disable"/>`` (or
``constraint``) is set, or when no two geoms on bodies of different weld groups have matching
``contype``/``conaffinity`` bits and there are no explicit ``<pair>``\\ s; this test ignores
MuJoCo's parent-child filter, so a model whose only matching geoms are on a parent and its
child is refused although MuJoCo would never collide them (disable contacts to run it).

Public API: `Chain`, `from_model`, `ChainParams`, `nominal_params`, `params_of`, `Kinematics`,
`kinematics`, `body_com`, `bias_force`, `mass_matrix`, `wrench_force`, `passive_force`, `euler`,
`step`; and, for callers that keep every scalar apart (the fused kernel,
`bioimp.sim._chain_kernel`), the same quantities as lists of scalars: `com_entries`,
`bias_entries`, `mass_entries`, `wrench_entries`, `euler_entries`.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bioimp import robots
from bioimp.errors import BioimpError
from bioimp.sim import _linalg

_PREFIX = "backend 'chain'"
_D = mujoco.mjtDisableBit
_E = mujoco.mjtEnableBit
# enable flags that leave the smooth dynamics of a constraint-free model as they are
_HARMLESS_ENABLE = (
    _E.mjENBL_ENERGY,
    _E.mjENBL_FWDINV,
    _E.mjENBL_INVDISCRETE,
    _E.mjENBL_OVERRIDE,
)
# disable flags the chain backend does not implement: (MJCF flag, what it switches off); the
# spring flag is harmless, joint stiffness being refused
_REFUSED_DISABLE = {
    _D.mjDSBL_DAMPER: (
        "damper",
        "the joint damping, which the chain backend always applies",
    ),
    _D.mjDSBL_ACTUATION: (
        "actuation",
        "the motors, which the chain backend always applies",
    ),
}


# ---------------------------------------------------------------------------------------------
# scalar arithmetic: a scalar is a Python float (a model constant) or a JAX array; products
# and sums with constant 0, 1 and -1 are folded away when the program is traced


def _mul(a, b):
    if isinstance(a, float):
        if a == 0.0:
            return 0.0
        if a == 1.0:
            return b
        if a == -1.0:
            return -b
        if isinstance(b, float):
            return a * b
    if isinstance(b, float):
        if b == 0.0:
            return 0.0
        if b == 1.0:
            return a
        if b == -1.0:
            return -a
    return a * b


def _add(a, b):
    if isinstance(a, float) and a == 0.0:
        return b
    if isinstance(b, float) and b == 0.0:
        return a
    return a + b


def _sub(a, b):
    if isinstance(b, float) and b == 0.0:
        return a
    if isinstance(a, float) and a == 0.0:
        return -b
    return a - b


def _sum(terms):
    out = 0.0
    for t in terms:
        out = _add(out, t)
    return out


def _dot(u, v):
    return _sum(_mul(a, b) for a, b in zip(u, v, strict=True))


def _cross(u, v):
    return (
        _sub(_mul(u[1], v[2]), _mul(u[2], v[1])),
        _sub(_mul(u[2], v[0]), _mul(u[0], v[2])),
        _sub(_mul(u[0], v[1]), _mul(u[1], v[0])),
    )


def _vadd(u, v):
    return tuple(_add(a, b) for a, b in zip(u, v, strict=True))


def _vsub(u, v):
    return tuple(_sub(a, b) for a, b in zip(u, v, strict=True))


def _scale(s, v):
    return tuple(_mul(s, a) for a in v)


def _matvec(m, v):
    """``m`` (3x3, rows) times ``v``."""
    return tuple(_dot(row, v) for row in m)


def _matmul(a, b):
    return tuple(
        tuple(_dot(a[i], (b[0][j], b[1][j], b[2][j])) for j in range(3))
        for i in range(3)
    )


def _const_vec(v):
    return tuple(float(x) for x in np.asarray(v, np.float64).reshape(3))


def _const_mat(m):
    m = np.asarray(m, np.float64).reshape(3, 3)
    return tuple(tuple(float(x) for x in row) for row in m)


def _quat_mat(quat):
    out = np.zeros(9)
    mujoco.mju_quat2Mat(out, np.asarray(quat, np.float64))
    return _const_mat(out)


_IDENTITY = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
_ZERO3 = (0.0, 0.0, 0.0)


def _stack(values, dtype, shape):
    """A JAX array of ``shape`` from nested tuples of scalars."""
    flat = []

    def walk(v):
        if isinstance(v, (tuple, list)):
            for x in v:
                walk(x)
        else:
            flat.append(jnp.asarray(v, dtype))

    walk(values)
    return jnp.stack(flat).reshape(shape)


# ---------------------------------------------------------------------------------------------
# the model


@dataclasses.dataclass(frozen=True)
class Chain:
    """The static facts of a serial hinge chain (from `from_model`), hashable by content.

    Bodies are MuJoCo's, the world (body 0) first; body ``b``'s parent is ``b - 1``. Constants
    are nested tuples of Python floats.

    Attributes:
      nv: number of hinge joints (= dofs = qpos entries = actuators).
      nbody: number of bodies, the world included.
      ee_body: the end-effector site's body, or None without a site.
      ee_site: the end-effector site's id, or None.
      body_names, joint_names: MuJoCo's names (``joint<i>``/``body<i>`` where unnamed).
      body_dof: per body, its hinge's dof index, or -1 for a body welded to its parent.
      body_pos: per body, its position in the parent's frame (m).
      body_rot: per body, its rotation in the parent's frame (from ``body_quat``).
      body_irot: per body, its principal inertia axes in its own frame (from ``body_iquat``).
      jnt_axis, jnt_pos: per dof, the hinge axis (unit) and anchor in its body's frame (m).
      qpos0: per dof, the angle (rad) at which the body has its ``body_pos``/``body_quat``.
      site_pos, site_rot: the end-effector site's pose in its body's frame, or None.
      gravity: m/s^2, zero when MuJoCo's gravity flag is disabled.
      timestep: s.
      eulerdamp: whether the Euler step integrates the damping implicitly (MuJoCo's default).
      ctrl_range: per actuator (lo, hi) N m where MuJoCo clamps the control (+-inf for an
        unlimited one), or None where it clamps none.
      force_range: the same for the actuator force (``forcelimited``).
      origin: O, the point about which spatial vectors are taken (the first joint's anchor, m).
      nominal: the model's own `ChainParams` values as nested tuples (field name, values).
    """

    nv: int
    nbody: int
    ee_body: int | None
    ee_site: int | None
    body_names: tuple
    joint_names: tuple
    body_dof: tuple
    body_pos: tuple
    body_rot: tuple
    body_irot: tuple
    jnt_axis: tuple
    jnt_pos: tuple
    qpos0: tuple
    site_pos: tuple | None
    site_rot: tuple | None
    gravity: tuple
    timestep: float
    eulerdamp: bool
    ctrl_range: tuple | None
    force_range: tuple | None
    origin: tuple
    nominal: tuple

    @functools.cached_property
    def first_moving(self) -> int:
        """The first body with a hinge: bodies before it are welded to the world."""
        return next(b for b in range(self.nbody) if self.body_dof[b] >= 0)

    def last_dof(self, body: int) -> int:
        """The dof of ``body`` or of its nearest ancestor with one (-1 for world-welded)."""
        for b in range(body, -1, -1):
            if self.body_dof[b] >= 0:
                return self.body_dof[b]
        return -1


def _name(model, kind, i, fallback):
    return mujoco.mj_id2name(model, kind, i) or f"{fallback}{i}"


def from_model(model: mujoco.MjModel) -> Chain:
    """The `Chain` of ``model``, or an error naming what keeps it from being one.

    Args:
      model: a MuJoCo model whose bodies form one path from the world, each body with no joint
        or one hinge joint, each hinge driven by its own plain motor (gear 1), with the Euler
        integrator and without contacts, joint limits, friction loss, springs, tendons,
        equality constraints, gravity compensation, fluid forces or plugins (pass the model
        through ``bioimp.sim._model.physics_model(model, "off")`` to drop its joint limits).

    Returns:
      The chain's static description.

    Raises:
      BioimpError: naming the first body or joint that breaks the chain and why, or the model
        option or field the chain backend does not implement.
    """
    bodies = robots.body_names(model)
    joints = robots.joint_names(model)
    flags, enable = int(model.opt.disableflags), int(model.opt.enableflags)
    no_constraint = bool(flags & _D.mjDSBL_CONSTRAINT)

    def refuse(what):
        raise BioimpError(f"{_PREFIX}: {what}")

    if model.njnt == 0:
        refuse("the model has no joints (the chain backend needs a chain of hinges)")
    hinge = int(mujoco.mjtJoint.mjJNT_HINGE)
    kind_names = {
        int(v): k.replace("mjJNT_", "").lower()
        for k, v in mujoco.mjtJoint.__members__.items()
        if k.startswith("mjJNT_")
    }
    for b in range(1, model.nbody):
        parent = int(model.body_parentid[b])
        if parent != b - 1:
            refuse(
                f"body {bodies[b]!r} is a second child of {bodies[parent]!r} (the chain "
                "backend needs a serial chain)"
            )
        if model.body_mocapid[b] >= 0:
            refuse(
                f"body {bodies[b]!r} is a mocap body (the chain backend needs a serial chain)"
            )
        if model.body_jntnum[b] > 1:
            names = [
                joints[j]
                for j in range(
                    model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b]
                )
            ]
            refuse(
                f"body {bodies[b]!r} has {model.body_jntnum[b]} joints {names} (the chain "
                "backend needs at most one hinge per body)"
            )
        if model.body_gravcomp[b] != 0:
            refuse(
                f"body {bodies[b]!r} has gravcomp={model.body_gravcomp[b]:g} (body_gravcomp "
                "must be 0)"
            )
        if model.body_jntnum[b] == 1:
            j = int(model.body_jntadr[b])
            name = joints[j]
            if model.jnt_type[j] != hinge:
                refuse(
                    f"joint {name!r} is a {kind_names.get(int(model.jnt_type[j]), '?')} joint "
                    "(the chain backend needs hinge joints)"
                )
            dof = int(model.jnt_dofadr[j])
            if model.jnt_stiffness[j] != 0:
                refuse(
                    f"joint {name!r} has stiffness {model.jnt_stiffness[j]:g} "
                    "(jnt_stiffness must be 0: springs are not implemented)"
                )
            for field, value in (
                ("jnt_stiffnesspoly", getattr(model, "jnt_stiffnesspoly", None)),
                ("dof_dampingpoly", getattr(model, "dof_dampingpoly", None)),
            ):
                row = (
                    value[j if field.startswith("jnt") else dof]
                    if value is not None
                    else 0
                )
                if np.any(np.asarray(row) != 0):
                    refuse(
                        f"joint {name!r} has {field} {np.asarray(row).tolist()} (must be 0: "
                        "only linear damping is implemented)"
                    )
            if model.dof_frictionloss[dof] != 0 and not (
                no_constraint or flags & _D.mjDSBL_FRICTIONLOSS
            ):
                refuse(
                    f"joint {name!r} has frictionloss {model.dof_frictionloss[dof]:g} "
                    "(dof_frictionloss must be 0: friction-loss constraints are not "
                    "implemented; the plant's smooth friction is an applied force)"
                )
            if model.jnt_limited[j] and not (no_constraint or flags & _D.mjDSBL_LIMIT):
                refuse(
                    f"joint {name!r} is limited (jnt_limited must be 0: joint-limit "
                    "constraints are not implemented; run with joint_limits='off')"
                )
            if getattr(model, "jnt_actfrclimited", np.zeros(model.njnt))[j]:
                refuse(
                    f"joint {name!r} has actuatorfrclimited (jnt_actfrclimited must be 0)"
                )
    if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        refuse(
            f"integrator {mujoco.mjtIntegrator(model.opt.integrator).name} (opt.integrator "
            "must be mjINT_EULER)"
        )
    for bit, (flag, what) in _REFUSED_DISABLE.items():
        if flags & bit:
            refuse(f'<flag {flag}="disable"/> switches off {what} (not implemented)')
    for name, bit in _E.__members__.items():
        if name != "mjNENABLE" and enable & int(bit) and bit not in _HARMLESS_ENABLE:
            refuse(f"enable flag {name} is set (not implemented by the chain backend)")
    for field in ("ntendon", "neq", "nflex", "nplugin"):
        if getattr(model, field, 0):
            refuse(f"the model has {field}={getattr(model, field)} (must be 0)")
    for field in ("density", "viscosity"):
        if getattr(model.opt, field) != 0:
            refuse(
                f"opt.{field}={getattr(model.opt, field):g} (fluid forces are not "
                "implemented; must be 0)"
            )
    if not (no_constraint or flags & _D.mjDSBL_CONTACT):
        _check_no_contacts(model, bodies, refuse)
    try:
        robots.check_controllable(model, source="the model")
    except BioimpError as err:
        refuse(str(err).removeprefix("robot: "))

    qpos0 = np.asarray(model.qpos0, np.float64)
    body_dof = []
    for b in range(model.nbody):
        if b > 0 and model.body_jntnum[b] == 1:
            body_dof.append(int(model.jnt_dofadr[model.body_jntadr[b]]))
        else:
            body_dof.append(-1)
    dofs = [d for d in body_dof if d >= 0]
    if dofs != list(range(model.nv)):
        refuse(f"the dofs are not in body order ({dofs})")

    site = robots.end_effector_site(model)
    ee_body = None if site is None else int(model.site_bodyid[site])
    gravity = (
        np.zeros(3) if flags & _D.mjDSBL_GRAVITY else np.asarray(model.opt.gravity)
    )
    clamp = not (flags & _D.mjDSBL_CLAMPCTRL)
    ctrl_range = _ranges(model.actuator_ctrllimited, model.actuator_ctrlrange, clamp)
    force_range = _ranges(model.actuator_forcelimited, model.actuator_forcerange, True)
    nominal = (
        ("body_mass", tuple(float(x) for x in model.body_mass)),
        ("body_inertia", tuple(_const_vec(x) for x in model.body_inertia)),
        ("body_ipos", tuple(_const_vec(x) for x in model.body_ipos)),
        ("dof_damping", tuple(float(x) for x in model.dof_damping)),
        ("dof_armature", tuple(float(x) for x in model.dof_armature)),
    )
    chain = Chain(
        nv=int(model.nv),
        nbody=int(model.nbody),
        ee_body=ee_body,
        ee_site=None if site is None else int(site),
        body_names=tuple(bodies),
        joint_names=tuple(joints),
        body_dof=tuple(body_dof),
        body_pos=tuple(_const_vec(p) for p in model.body_pos),
        body_rot=tuple(_quat_mat(q) for q in model.body_quat),
        body_irot=tuple(_quat_mat(q) for q in model.body_iquat),
        jnt_axis=tuple(_const_vec(model.jnt_axis[j]) for j in range(model.njnt)),
        jnt_pos=tuple(_const_vec(model.jnt_pos[j]) for j in range(model.njnt)),
        qpos0=tuple(float(x) for x in qpos0),
        site_pos=None if site is None else _const_vec(model.site_pos[site]),
        site_rot=None if site is None else _quat_mat(model.site_quat[site]),
        gravity=_const_vec(gravity),
        timestep=float(model.opt.timestep),
        eulerdamp=not (flags & _D.mjDSBL_EULERDAMP),
        ctrl_range=ctrl_range,
        force_range=force_range,
        origin=_ZERO3,
        nominal=nominal,
    )
    # the first joint's anchor is fixed in the world: a constant of the traced kinematics
    kin = kinematics(chain, np.zeros(chain.nv), _anchor_only=True)
    return dataclasses.replace(chain, origin=_const_vec(kin.anchor[0]))


def _ranges(limited, ranges, on):
    """Per actuator (lo, hi), +-inf where unlimited; None where none is limited (or ``on``
    is False)."""
    limited = np.asarray(limited, bool)
    if not on or not limited.any():
        return None
    rng = np.array(ranges, np.float64)
    rng[~limited] = (-np.inf, np.inf)
    return tuple((float(lo), float(hi)) for lo, hi in rng)


def _clamp(values, ranges):
    """Scalars clamped to per-entry (lo, hi) bounds (None: as they are)."""
    if ranges is None:
        return values
    out = []
    for v, (lo, hi) in zip(values, ranges, strict=True):
        if lo > -np.inf:
            v = jnp.maximum(v, lo)
        if hi < np.inf:
            v = jnp.minimum(v, hi)
        out.append(v)
    return out


def _check_no_contacts(model, bodies, refuse):
    if model.npair:
        refuse(
            f"the model has {model.npair} contact <pair>s and contacts are enabled "
            '(add <flag contact="disable"/>)'
        )
    weld = np.asarray(model.geom_bodyid)
    weld = np.asarray(model.body_weldid)[weld]
    ctype, caff = np.asarray(model.geom_contype), np.asarray(model.geom_conaffinity)
    for i in range(model.ngeom):
        for j in range(i + 1, model.ngeom):
            if weld[i] == weld[j]:
                continue
            if (ctype[i] & caff[j]) or (ctype[j] & caff[i]):
                gi = _name(model, mujoco.mjtObj.mjOBJ_GEOM, i, "geom")
                gj = _name(model, mujoco.mjtObj.mjOBJ_GEOM, j, "geom")
                refuse(
                    f"geoms {gi!r} (body {bodies[model.geom_bodyid[i]]!r}) and {gj!r} (body "
                    f"{bodies[model.geom_bodyid[j]]!r}) can collide (contype/conaffinity) and "
                    "contacts are enabled; the chain backend has no contacts (add <flag "
                    'contact="disable"/> or set contype=conaffinity=0)'
                )


# ---------------------------------------------------------------------------------------------
# parameters


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class ChainParams:
    """The simulated arm's parameters (one configuration; see `bioimp.sim.PlantParams`).

    Attributes:
      body_mass: (nbody,) kg.
      body_inertia: (nbody, 3) kg m^2, principal moments about the centre of mass.
      body_ipos: (nbody, 3) m, the centre of mass in the body's frame.
      dof_damping: (nv,) N m s/rad.
      dof_armature: (nv,) kg m^2.
    """

    body_mass: jax.Array
    body_inertia: jax.Array
    body_ipos: jax.Array
    dof_damping: jax.Array
    dof_armature: jax.Array


def nominal_params(chain: Chain, dtype=jnp.float32) -> ChainParams:
    """The model's own parameters as arrays of ``dtype``."""
    return ChainParams(
        **{k: jnp.asarray(np.array(v, np.float64), dtype) for k, v in chain.nominal}
    )


def params_of(plant) -> ChainParams:
    """The `ChainParams` of an unbatched `bioimp.sim.PlantParams` (its friction is left to the
    caller, as an applied joint force)."""
    return ChainParams(
        body_mass=plant.body_mass,
        body_inertia=plant.body_inertia,
        body_ipos=plant.body_ipos,
        dof_damping=plant.dof_damping,
        dof_armature=plant.dof_armature,
    )


# ---------------------------------------------------------------------------------------------
# kinematics


@functools.partial(
    jax.tree_util.register_dataclass,
    data_fields=["rot", "pos", "axis", "anchor", "site_pos", "site_rot"],
    meta_fields=["dtype"],
)
@dataclasses.dataclass(frozen=True)
class Kinematics:
    """The chain's poses at one configuration (``mj_kinematics``), as tuples of scalars.

    Attributes:
      rot: per body, its world rotation (``xmat``), 3 rows of 3.
      pos: per body, its frame's world position (``xpos``), m.
      axis: per dof, the hinge's world axis (``xaxis``).
      anchor: per dof, the hinge's world anchor (``xanchor``), m.
      site_pos, site_rot: the end-effector site's world position (m) and rotation, or None.
      dtype: the arrays' dtype.
    """

    rot: tuple
    pos: tuple
    axis: tuple
    anchor: tuple
    site_pos: tuple | None
    site_rot: tuple | None
    dtype: object

    @property
    def xpos(self) -> jax.Array:
        """(nbody, 3) body frame positions, m."""
        return _stack(self.pos, self.dtype, (len(self.pos), 3))

    @property
    def xmat(self) -> jax.Array:
        """(nbody, 3, 3) body rotations."""
        return _stack(self.rot, self.dtype, (len(self.rot), 3, 3))

    @property
    def site_xpos(self) -> jax.Array | None:
        """(3,) the end-effector site's world position in m, or None without a site."""
        return (
            None if self.site_pos is None else _stack(self.site_pos, self.dtype, (3,))
        )

    @property
    def site_xmat(self) -> jax.Array | None:
        """(3, 3) the end-effector site's world rotation, or None without a site."""
        return (
            None if self.site_rot is None else _stack(self.site_rot, self.dtype, (3, 3))
        )


def _sincos(angle):
    """(sin, cos) of a scalar array: JAX's own functions."""
    return jnp.sin(angle), jnp.cos(angle)


def _hinge_rotation(axis, angle, sincos=_sincos):
    """The rotation by ``angle`` (rad, a scalar array) about the constant unit axis ``a``:
    Rodrigues' I + sin [a]x + (1 - cos) (a a^T - I), with the constant factors formed first so
    that a coordinate axis keeps its own row and column exact (and its zeros unformed)."""
    s, c = sincos(angle)
    v = 1.0 - c
    skew = (
        (0.0, -axis[2], axis[1]),
        (axis[2], 0.0, -axis[0]),
        (-axis[1], axis[0], 0.0),
    )
    out = []
    for i in range(3):
        row = []
        for j in range(3):
            outer = float(axis[i] * axis[j] - (1.0 if i == j else 0.0))
            row.append(
                _add(
                    _add(1.0 if i == j else 0.0, _mul(float(skew[i][j]), s)),
                    _mul(outer, v),
                )
            )
        out.append(tuple(row))
    return tuple(out)


def kinematics(chain: Chain, q, _anchor_only: bool = False, sincos=None) -> Kinematics:
    """Body, joint and end-effector-site poses at joint angles ``q`` (nv,) rad.

    Args:
      chain: the model.
      q: (nv,) joint angles (``qpos``), rad, or a sequence of nv scalar arrays; its dtype is
        the result's.
      sincos: ``angle -> (sin, cos)`` of each joint's turn (None: JAX's; the fused
        kernel's float32 one is shorter code, `bioimp.sim._chain_kernel.sincos_f32`).

    Returns:
      `Kinematics` (independent of the plant's parameters).
    """
    sincos = sincos or _sincos
    if _anchor_only:
        dtype = np.dtype(np.float64)
    elif isinstance(
        q, (tuple, list)
    ):  # one scalar array per joint (the fused kernel's)
        dtype = q[0].dtype
    else:
        q = jnp.asarray(q)
        dtype = q.dtype
    rot, pos, axes, anchors = [_IDENTITY], [_ZERO3], [], []
    for b in range(1, chain.nbody):
        r = _matmul(rot[b - 1], chain.body_rot[b])
        p = _vadd(pos[b - 1], _matvec(rot[b - 1], chain.body_pos[b]))
        dof = chain.body_dof[b]
        if dof >= 0:
            jpos = chain.jnt_pos[dof]
            anchor = _vadd(p, _matvec(r, jpos))
            axes.append(_matvec(r, chain.jnt_axis[dof]))
            anchors.append(anchor)
            if _anchor_only:
                break
            angle = q[dof] - chain.qpos0[dof]
            r = _matmul(r, _hinge_rotation(chain.jnt_axis[dof], angle, sincos))
            p = _vsub(anchor, _matvec(r, jpos))
        rot.append(r)
        pos.append(p)
    site_pos = site_rot = None
    if chain.ee_body is not None and not _anchor_only:
        r, p = rot[chain.ee_body], pos[chain.ee_body]
        site_pos = _vadd(p, _matvec(r, chain.site_pos))
        site_rot = _matmul(r, chain.site_rot)
    return Kinematics(
        rot=tuple(rot),
        pos=tuple(pos),
        axis=tuple(axes),
        anchor=tuple(anchors),
        site_pos=site_pos,
        site_rot=site_rot,
        dtype=dtype,
    )


def _com(chain, params, kin, body):
    """The body's centre of mass (tuple), m."""
    ipos = tuple(params.body_ipos[body, k] for k in range(3))
    return _vadd(kin.pos[body], _matvec(kin.rot[body], ipos))


def body_com(
    chain: Chain, params: ChainParams, kin: Kinematics, body: int
) -> jax.Array:
    """(3,) world position of ``body``'s centre of mass (``xipos``) with ``params``' ipos, m."""
    return _stack(com_entries(chain, params, kin, body), kin.dtype, (3,))


def com_entries(chain: Chain, params, kin: Kinematics, body: int) -> tuple:
    """`body_com` as a tuple of 3 scalars."""
    return _com(chain, params, kin, body)


# ---------------------------------------------------------------------------------------------
# dynamics


_PAIRS = ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))


class _Body:
    """One moving body's inertia in the world: mass ``m``, centre of mass ``c`` (less O) and
    the rotational inertia about it, ``inertia`` = (xx, yy, zz, xy, xz, yz) of G diag(d) G^T,
    G the principal axes in the world and d the principal moments."""

    def __init__(self, chain, params, kin, b):
        self.m = params.body_mass[b]
        self.c = _vsub(_com(chain, params, kin, b), chain.origin)
        g = _matmul(kin.rot[b], chain.body_irot[b])
        gd = [
            [_mul(g[i][k], params.body_inertia[b, k]) for k in range(3)]
            for i in range(3)
        ]
        self.inertia = tuple(_dot(gd[i], g[j]) for i, j in _PAIRS)

    def rot_inertia(self, w):
        """I_c w."""
        xx, yy, zz, xy, xz, yz = self.inertia
        return _matvec(((xx, xy, xz), (xy, yy, yz), (xz, yz, zz)), w)

    def inertia_about_origin(self):
        """(m, m c, I about O as (xx, yy, zz, xy, xz, yz)): the parallel-axis theorem."""
        c, m = self.c, self.m
        cc = _dot(c, c)
        entries = []
        for (i, j), ic in zip(_PAIRS, self.inertia, strict=True):
            par = _sub(cc, _mul(c[i], c[i])) if i == j else -_mul(c[i], c[j])
            entries.append(_add(ic, _mul(m, par)))
        return m, _scale(m, c), tuple(entries)


def _moving_bodies(chain):
    return range(chain.first_moving, chain.nbody)


def _bodies(chain, params, kin):
    """Per body, its `_Body` (None for the bodies welded to the world)."""
    return [
        _Body(chain, params, kin, b) if b >= chain.first_moving else None
        for b in range(chain.nbody)
    ]


def _cdof(chain, kin):
    """Per dof, its spatial motion axis (a, (x - O) x a)."""
    return [
        (a, _cross(_vsub(x, chain.origin), a))
        for a, x in zip(kin.axis, kin.anchor, strict=True)
    ]


def _vector(values, dtype):
    return jnp.stack([jnp.asarray(v, dtype) for v in values])


def bias_force(
    chain: Chain, params: ChainParams, kin: Kinematics, qvel, velocity: bool = True
) -> jax.Array:
    """(nv,) ``qfrc_bias`` (N m): the joint forces of gravity and of the velocity products.

    Recursive Newton-Euler with zero joint acceleration (``mj_rne``): spatial velocities and
    accelerations out along the chain (the base accelerating at -gravity), each body's
    Newton-Euler force at its centre of mass, the forces summed back and projected on each
    dof's axis.

    Args:
      chain, params, kin: the model, the plant's parameters and `kinematics` at ``q``.
      qvel: (nv,) joint velocities, rad/s (ignored where ``velocity`` is False).
      velocity: False for gravity alone (the bias force at zero velocity).
    """
    return _vector(bias_entries(chain, params, kin, qvel, velocity), kin.dtype)


def bias_entries(
    chain: Chain, params, kin: Kinematics, qvel, velocity: bool = True
) -> list:
    """`bias_force` as a list of nv scalars (a Python float where a term is the constant 0);
    ``qvel`` a (nv,) array or a sequence of nv scalars."""
    return _bias(chain, _bodies(chain, params, kin), _cdof(chain, kin), qvel, velocity)


def _bias(chain, bodies, cdof, qvel, velocity):
    qd = [qvel[i] for i in range(chain.nv)] if velocity else [0.0] * chain.nv
    # spatial velocity (w, v) and acceleration (alpha, acc) at O; zero velocities are the
    # constant 0.0, so gravity alone folds to each body's weight and its moment
    w = v = alpha = _ZERO3
    acc = tuple(-g for g in chain.gravity)
    forces = [None] * chain.nbody
    for b in _moving_bodies(chain):
        dof = chain.body_dof[b]
        if dof >= 0:
            sw, sv = _scale(qd[dof], cdof[dof][0]), _scale(qd[dof], cdof[dof][1])
            w, v = _vadd(w, sw), _vadd(v, sv)
            # the dof's axis moves with the body: (w, v) x (sw, sv), the motion cross product
            alpha = _vadd(alpha, _cross(w, sw))
            acc = _vadd(acc, _vadd(_cross(w, sv), _cross(v, sw)))
        body = bodies[b]
        c = body.c
        vc = _vadd(v, _cross(w, c))  # the centre of mass's velocity and acceleration
        ac = _vadd(_vadd(acc, _cross(alpha, c)), _cross(w, vc))
        f = _scale(body.m, ac)
        n = _vadd(body.rot_inertia(alpha), _cross(w, body.rot_inertia(w)))
        forces[b] = (_vadd(n, _cross(c, f)), f)
    return _project(chain, cdof, forces)


def _project(chain, cdof, forces):
    """Each dof's axis dotted with the sum of the spatial forces of the bodies it moves."""
    total = (_ZERO3, _ZERO3)
    out = [None] * chain.nv
    for b in reversed(_moving_bodies(chain)):
        total = (_vadd(total[0], forces[b][0]), _vadd(total[1], forces[b][1]))
        dof = chain.body_dof[b]
        if dof >= 0:
            out[dof] = _add(_dot(cdof[dof][0], total[0]), _dot(cdof[dof][1], total[1]))
    return out


def _mass_entries(chain, params, bodies, cdof):
    """The mass matrix as nested lists of scalars (nv x nv), armature included: each dof's
    unit motion times the composite inertia of the bodies it moves, on each ancestor dof."""
    nv = chain.nv
    m, h, inert = 0.0, _ZERO3, (0.0,) * 6
    out = [[None] * nv for _ in range(nv)]
    for b in reversed(_moving_bodies(chain)):
        mb, hb, ib = bodies[b].inertia_about_origin()
        m, h = _add(m, mb), _vadd(h, hb)
        inert = tuple(_add(x, y) for x, y in zip(inert, ib, strict=True))
        j = chain.body_dof[b]
        if j < 0:
            continue
        xx, yy, zz, xy, xz, yz = inert
        full = ((xx, xy, xz), (xy, yy, yz), (xz, yz, zz))
        w, v = cdof[j]
        f = _vadd(_scale(m, v), _cross(w, h))
        n = _vadd(_matvec(full, w), _cross(h, v))
        for i in range(j + 1):
            value = _add(_dot(cdof[i][0], n), _dot(cdof[i][1], f))
            if i == j:
                value = _add(value, params.dof_armature[j])
            out[i][j] = out[j][i] = value
    return out


def mass_matrix(chain: Chain, params: ChainParams, kin: Kinematics) -> jax.Array:
    """(nv, nv) joint-space inertia (kg m^2; ``mj_fullM`` of ``qM``), armature included:
    the composite-rigid-body algorithm (``mj_crb``)."""
    return _stack(mass_entries(chain, params, kin), kin.dtype, (chain.nv, chain.nv))


def mass_entries(chain: Chain, params, kin: Kinematics) -> list:
    """`mass_matrix` as nested lists of scalars (nv x nv)."""
    return _mass_entries(chain, params, _bodies(chain, params, kin), _cdof(chain, kin))


def wrench_force(
    chain: Chain, params: ChainParams, kin: Kinematics, wrench
) -> jax.Array:
    """(nv,) joint force (N m) of a wrench on the end-effector's body (``mj_applyFT``).

    Args:
      chain, params, kin: the model, the plant's parameters and `kinematics` at ``q``.
      wrench: (6,) the body's ``xfrc_applied`` row: force (N) and torque (N m), world frame,
        acting at the body's centre of mass (with ``params``' ipos).
    """
    return _vector(wrench_entries(chain, params, kin, wrench), kin.dtype)


def wrench_entries(chain: Chain, params, kin: Kinematics, wrench) -> list:
    """`wrench_force` as a list of nv scalars; ``wrench`` a (6,) array or 6 scalars."""
    return _wrench(chain, params, kin, wrench)


def _wrench(chain, params, kin, wrench):
    if chain.ee_body is None:
        raise BioimpError(f"{_PREFIX}: wrench: the model has no end-effector site")
    body = chain.ee_body
    force = tuple(wrench[k] for k in range(3))
    torque = tuple(wrench[3 + k] for k in range(3))
    c = _vsub(_com(chain, params, kin, body), chain.origin)
    moment = _vadd(torque, _cross(c, force))
    cdof = _cdof(chain, kin)
    last = chain.last_dof(body)
    out = [
        _add(_dot(cdof[i][0], moment), _dot(cdof[i][1], force)) if i <= last else 0.0
        for i in range(chain.nv)
    ]
    return out


def passive_force(chain: Chain, params: ChainParams, qvel) -> jax.Array:
    """(nv,) joint damping force ``-dof_damping * qvel``, N m (``qfrc_passive``)."""
    return -params.dof_damping * qvel


class _Entries:
    """A square matrix as nested lists of scalars, indexed ``[i, j]`` as `_linalg.solve_spd`
    reads it: the unrolled solve then runs on the scalars themselves, where a stacked array
    would be assembled only to be sliced apart again."""

    def __init__(self, rows):
        self.rows = rows
        self.shape = (len(rows), len(rows))

    def __getitem__(self, index):
        i, j = index
        return self.rows[i][j]


def euler(chain: Chain, params: ChainParams, m, q, qvel, qfrc_smooth):
    """MuJoCo's Euler step (``mj_Euler``) from the smooth joint force.

    Args:
      chain, params: the model and the plant's parameters.
      m: (nv, nv) mass matrix (`mass_matrix`), kg m^2.
      q, qvel: (nv,) joint angles (rad) and velocities (rad/s).
      qfrc_smooth: (nv,) passive + actuator + applied - bias force, N m.

    Returns:
      (q_next, qvel_next): ``qacc`` solves ``(M + h diag(dof_damping)) qacc = qfrc_smooth``
      (plain M where the model disables Euler damping), ``qvel_next = qvel + h qacc``,
      ``q_next = q + h qvel_next``.
    """
    rows = m.rows if isinstance(m, _Entries) else _rows(m, chain.nv)
    return _euler(
        chain, params, rows, q, qvel, [qfrc_smooth[i] for i in range(chain.nv)]
    )


def _rows(m, n):
    return [[m[i, j] for j in range(n)] for i in range(n)]


def _damped(chain, params, rows):
    """The Euler step's matrix: M + h diag(dof_damping) (M itself without Euler damping)."""
    if not chain.eulerdamp:
        return rows
    rows = [list(r) for r in rows]
    for i in range(chain.nv):
        rows[i][i] = _add(rows[i][i], chain.timestep * params.dof_damping[i])
    return rows


def _euler(chain, params, rows, q, qvel, qfrc):
    h = chain.timestep
    qacc = _linalg.solve_spd(_Entries(_damped(chain, params, rows)), qfrc)
    qvel_next = qvel + h * qacc
    return q + h * qvel_next, qvel_next


def euler_entries(chain: Chain, params, rows, q, qvel, qfrc) -> tuple[list, list]:
    """`euler` on entries: ``rows`` the mass matrix as nested lists of scalars (nv x nv),
    ``q``, ``qvel`` and ``qfrc`` sequences of nv scalars; returns (q_next, qvel_next) as lists
    of scalars, each entry the arithmetic `euler` does for it."""
    h = chain.timestep
    qacc = _linalg.solve_spd_entries(_Entries(_damped(chain, params, rows)), qfrc)
    qvel_next = [qvel[i] + h * qacc[i] for i in range(chain.nv)]
    return [q[i] + h * qvel_next[i] for i in range(chain.nv)], qvel_next


def step(
    chain: Chain,
    params: ChainParams,
    q,
    qvel,
    ctrl,
    qfrc_applied=None,
    wrench=None,
    kin: Kinematics | None = None,
):
    """One ``mj_step`` of the plain model: kinematics, bias, mass matrix, passive and actuator
    forces, then `euler`.

    Args:
      chain, params: the model and the plant's parameters.
      q, qvel: (nv,) joint angles (rad) and velocities (rad/s).
      ctrl: (nv,) motor controls = joint torques, N m, clamped to the motors' ``ctrlrange``
        and ``forcerange`` as MuJoCo does.
      qfrc_applied: (nv,) applied joint force (N m) or None.
      wrench: (6,) ``xfrc_applied`` row of the end-effector's body (force N, torque N m, at its
        centre of mass) or None.
      kin: `kinematics` at ``q`` where the caller has it already (a closed loop that
        observed the end effector), else None to compute it.

    Returns:
      (q_next, qvel_next).
    """
    nv = chain.nv
    if kin is None:
        kin = kinematics(chain, q)
    # MuJoCo's motors (gain and gear 1): the control clamped, then the force
    u = _clamp(
        _clamp([ctrl[i] for i in range(nv)], chain.ctrl_range), chain.force_range
    )
    # the bodies' world inertias and the dofs' axes once, for the bias and the mass matrix;
    # everything stays scalars up to the solve's result
    bodies, cdof = _bodies(chain, params, kin), _cdof(chain, kin)
    bias = _bias(chain, bodies, cdof, qvel, True)
    smooth = [
        _sub(_add(-params.dof_damping[i] * qvel[i], u[i]), bias[i]) for i in range(nv)
    ]
    if qfrc_applied is not None:
        smooth = [_add(smooth[i], qfrc_applied[i]) for i in range(nv)]
    if wrench is not None:
        applied = _wrench(chain, params, kin, wrench)
        smooth = [_add(smooth[i], applied[i]) for i in range(nv)]
    rows = _mass_entries(chain, params, bodies, cdof)
    return _euler(chain, params, rows, q, qvel, smooth)
