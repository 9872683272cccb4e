"""The MJX backend: the closed loop of `bioimp.sim._loop` on MuJoCo MJX's physics step.

The general differentiable path (any model MJX runs, joint limits as constraints included):
`rollout` is a pure function of (gains, reference, force), so `jax.vmap`, `jax.jit` and
`jax.grad` apply to it. The physics step is MuJoCo's ``mj_step`` split as
``mj_step1``/``mj_step2`` are in C: position and velocity stages at the current state (so the
controller sees the current ``qfrc_bias`` and end-effector pose), then the controls, then actuation,
acceleration, constraint solve where the model has constraint rows, and the Euler integrator with
implicit joint damping -- the same sequence the C backend runs, which keeps the two comparable.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

# mujoco.mjx prints "Failed to import warp" to stdout when the optional warp backend is absent;
# keep that out of the output of every program that imports bioimp
with contextlib.redirect_stdout(io.StringIO()):
    from mujoco import mjx

from bioimp import robots
from bioimp.errors import BioimpError
from bioimp.sim import _linalg, _loop, _mjx_static_index
from bioimp.sim._loop import Observation
from bioimp.sim._model import joint_range, physics_model
from bioimp.sim._options import SimOptions

MATMUL_PRECISION = "highest"  # true float32 products on every device (see `rollout`)


def _tree_sums(mx):
    """The kinematic tree's sums as constant 0/1 matrices: ``up[b, i]`` is 1 where dof ``i``
    moves body ``b`` (its body is ``b`` or an ancestor of it), ``down[i, b]`` is 1 where body
    ``b`` is in the subtree that dof ``i`` moves. RNE's forward pass (each body's acceleration
    sums the dofs above it) and its backward pass (each dof's force sums the bodies below it)
    are then one product each, where MJX's `scan.body_tree` takes one step per tree level."""
    parent = np.asarray(mx.body_parentid)
    dof_body = np.asarray(mx.dof_bodyid)
    nbody = parent.shape[0]
    above = np.eye(nbody)  # above[b, a]: a is b or an ancestor of b
    for b in range(1, nbody):
        above[b] = above[parent[b]]
        above[b, b] = 1.0
    up = above[:, dof_body]
    return up, up.T


def _bias_force(mx, d, velocity: bool):
    """The bias force of model ``mx`` at the motion dofs, velocities and body poses of ``d``:
    RNE with zero joint acceleration (MJX's `mjx.rne`, smooth.py), or gravity alone where
    ``velocity`` is False. ``mx`` is the nominal model and ``d`` the plant's state under a
    plant (`_nominal_compensation`), or both the nominal model's. Each body's spatial inertia
    is applied at its centre of mass rather than assembled as MJX's composite inertia
    ``cinert``: for a motion (w, v) at the frame's origin o, with r the centre of mass less o,
    the momentum is m v_c (v_c = v + w x r) and its moment about o is R (I * R^T w) + r x m v_c,
    where R is the inertia frame (``ximat``) and I the principal inertia. RNE's two tree scans
    are the products of `_tree_sums`. The sums run in another order than MJX's, so results
    agree to float rounding (tests)."""
    dtype = d.xpos.dtype
    up, down = _tree_sums(mx)
    gravity = jnp.asarray(mx.opt.gravity, dtype)
    if mx.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
        gravity = jnp.zeros_like(gravity)
    mass = jnp.asarray(mx.body_mass, dtype)[:, None]
    # the model's centres of mass on the body frames of d, from the frame's origin
    com = d.xpos + jnp.einsum("bij,bj->bi", d.xmat, jnp.asarray(mx.body_ipos, dtype))
    r = com - d.subtree_com[jnp.asarray(mx.body_rootid)]

    # gravity alone: each body's weight m (-g) at its centre of mass, whose subtree sums need
    # only the sums of m and m r below each dof
    if not velocity:
        subtree_mass = jnp.asarray(down @ np.asarray(mx.body_mass), dtype)[:, None]
        moment = jnp.cross(jnp.asarray(down, dtype) @ (mass * r), -gravity)
        weight = subtree_mass * -gravity
        return jnp.sum(d.cdof * jnp.concatenate([moment, weight], -1), -1)

    up, down = jnp.asarray(up, dtype), jnp.asarray(down, dtype)
    inertia, rot = jnp.asarray(mx.body_inertia, dtype), d.ximat

    # the spatial inertia times motions (..., nbody, 3): (moment about o, momentum), with
    # local = I R^T w; the 3x3 products are written out as sums of columns, which XLA fuses
    # with the rest (an einsum here is a separate dot kernel: 1.4 kB more per
    # configuration-step by XLA:CPU's count)
    def momentum(w, v):
        lin = mass * (v + jnp.cross(w, r))
        local = inertia * sum(rot[:, i, :] * w[..., i : i + 1] for i in range(3))
        moment = sum(rot[:, :, i] * local[..., i : i + 1] for i in range(3))
        return moment + jnp.cross(r, lin), lin

    # the acceleration with zero joint acceleration (gravity as the base's upward
    # acceleration, the dofs' velocity products), and the velocity: their momenta at once
    cacc = up @ (d.cdof_dot * d.qvel[:, None])
    w, v = d.cvel[:, :3], d.cvel[:, 3:]
    ang, lin = momentum(
        jnp.stack([cacc[:, :3], w]), jnp.stack([cacc[:, 3:] - gravity, v])
    )
    ang = ang[0] + jnp.cross(w, ang[1]) + jnp.cross(v, lin[1])
    lin = lin[0] + jnp.cross(w, lin[1])
    return jnp.sum(d.cdof * (down @ jnp.concatenate([ang, lin], -1)), -1)


def _dof_ancestry(mx) -> np.ndarray:
    """``a[i, j]`` is True where dof ``j`` is dof ``i`` or one of its ancestors: the entries
    of MuJoCo's lower-triangular ``qM``."""
    parent = np.asarray(mx.dof_parentid)
    nv = parent.shape[0]
    a = np.eye(nv, dtype=bool)
    for i in range(nv):
        j = parent[i]
        while j >= 0:
            a[i, j] = True
            j = parent[j]
    return a


def _inert_mul(inertia, motion):
    """The force of MuJoCo's 10-number inertias (``cinert``: the inertia matrix's xx, yy, zz,
    xy, xz, yz, then mass times the centre of mass, then the mass) on spatial motions
    (angular, linear), over the leading axes (MuJoCo's ``mju_mulInertVec``)."""
    i = [inertia[..., k] for k in range(10)]
    w, v = motion[..., :3], motion[..., 3:]
    matrix = ((i[0], i[3], i[4]), (i[3], i[1], i[5]), (i[4], i[5], i[2]))
    ang = jnp.stack([sum(row[k] * w[..., k] for k in range(3)) for row in matrix], -1)
    pos = inertia[..., 6:9]
    ang = ang + jnp.cross(pos, v)
    lin = i[9][..., None] * v - jnp.cross(pos, w)
    return jnp.concatenate([ang, lin], -1)


def _mass_matrix(mx, d):
    """MuJoCo's dense joint-space inertia ``qM`` (MJX's `crb` and `make_m`, smooth.py) at the
    poses of ``d``. Each dof's composite inertia, the sum of ``cinert`` over the subtree the
    dof moves, is one product with `_tree_sums`' ``down`` matrix, where MJX's `crb` sums them
    by a reverse tree scan (one slow reduction kernel a step on the GPU; BENCHMARKS.md). Then
    F_i = composite inertia times cdof_i, and qM[i, j] = F_i . cdof_j where dof j is dof i or an
    ancestor of it, mirrored, plus the armature on the diagonal. The sums run in another order
    than MJX's, so results agree to float rounding (tests)."""
    dtype = d.xpos.dtype
    _, down = _tree_sums(mx)
    composite = jnp.asarray(down, dtype) @ d._impl.cinert  # (nv, 10)
    force = _inert_mul(composite, d.cdof)
    lower = jnp.where(_dof_ancestry(mx), force @ d.cdof.T, 0.0)
    armature = jnp.asarray(mx.dof_armature, dtype)
    return lower + jnp.tril(lower, -1).T + jnp.diag(armature)


def _nominal_compensation(mx, d, compensation: str):
    """The compensation of the nominal model ``mx`` at the measured state of ``d`` (whose
    derived fields are the plant's): the bias force (or gravity alone) with the nominal
    masses, inertias and centres of mass. The joints' kinematics are shared (a plant differs
    from the nominal model in its masses, inertias, centres of mass and joints' dynamics, not
    its link geometry, `bioimp.sim._plant`), so the plant's motion dofs and velocities serve as
    they are, and so do its body poses, on which the nominal centres of mass are placed
    (`_bias_force`). This skips the nominal model's own kinematics, centre-of-mass and
    velocity passes."""
    if compensation == "none":
        return jnp.zeros_like(d.qfrc_bias)
    return _bias_force(mx, d, velocity=compensation == "bias")


def plant_model(plant: Plant, params):
    """The device model of the simulated arm (`bioimp.sim._plant.PlantParams`, unbatched), and
    its copy for `_physics_step`'s damped advance."""
    dtype = plant.mx.body_mass.dtype
    mx = plant.mx.replace(
        body_mass=jnp.asarray(params.body_mass, dtype),
        body_inertia=jnp.asarray(params.body_inertia, dtype),
        body_ipos=jnp.asarray(params.body_ipos, dtype),
        dof_damping=jnp.asarray(params.dof_damping, dtype),
        dof_armature=jnp.asarray(params.dof_armature, dtype),
    )
    advance = None if plant.mx_advance is None else mx.replace(opt=plant.mx_advance.opt)
    return mx, advance


def _physics_step(
    plant, mx, mx_advance, d, ctrl, wrench=None, qfrc=None, damping_solve="unrolled"
):
    """Actuation, acceleration, constraint solve where there are rows, Euler (`mjx.euler`).

    Where the model has joint damping, Euler integrates it implicitly: MuJoCo solves
    ``(M + h diag(damping)) qacc = qfrc_smooth + qfrc_constraint``. For a small arm that solve is
    done here by `bioimp.sim._linalg.solve_spd` (the same Cholesky, unrolled) and `mjx.euler`
    then runs on a copy of the model with that step switched off, so it only advances the state
    with it. As in MuJoCo (and `mjx.euler`), ``qacc`` and the solver's next warm start stay the
    undamped (constrained) acceleration. Without constraints nothing in the loop reads that
    acceleration, so its solve is dead code that XLA removes; and the smooth force is summed
    here rather than by `mjx.fwd_acceleration`, whose ``xfrc_accumulate`` maps the Cartesian
    wrench of every body to joint space (a Jacobian per body, each step) where only the
    end-effector's body can carry one: `_smooth_force`. Results equal MJX's own sequence up to
    float rounding (tests). ``mx`` and ``mx_advance`` are the plant's (the nominal model's
    unless the plant differs); ``wrench`` the (6,) ``xfrc_applied`` row of the end-effector's
    body (`wrench_at_site`) or None; ``qfrc`` an applied joint force (the plant's friction) or
    None.
    """
    d = d.replace(ctrl=ctrl)
    if qfrc is not None:
        d = d.replace(qfrc_applied=qfrc)
    d = mjx.fwd_actuation(mx, d)
    if mx_advance is None or damping_solve == "mjx" or plant.has_constraints:
        if wrench is not None:
            d = d.replace(xfrc_applied=d.xfrc_applied.at[plant.body].set(wrench))
        d = mjx.fwd_acceleration(mx, d)
        d = mjx.solve(mx, d) if plant.has_constraints else d.replace(qacc=d.qacc_smooth)
        if mx_advance is None or damping_solve == "mjx":
            return mjx.euler(mx, d)
        qfrc_total = d.qfrc_smooth + d.qfrc_constraint
        m = mjx.full_m(mx, d)
    else:
        qfrc_total = _smooth_force(plant, mx, d, wrench)
        # MJX's own M, from fwd_position, is then unread and XLA drops its composite-inertia
        # pass
        m = _mass_matrix(mx, d)
        # the undamped acceleration, as MJX's qacc_smooth; nothing in the loop reads it
        qacc = _linalg.solve_spd(m, qfrc_total)
        d = d.replace(qfrc_smooth=qfrc_total, qacc_smooth=qacc, qacc=qacc)
    m_damped = m + jnp.diag(mx.opt.timestep * mx.dof_damping)
    out = mjx.euler(mx_advance, d.replace(qacc=_linalg.solve_spd(m_damped, qfrc_total)))
    return out.replace(qacc=d.qacc, qacc_warmstart=d.qacc)


def _smooth_force(plant, mx, d, wrench):
    """`mjx.fwd_acceleration`'s ``qfrc_smooth``: passive, actuator and applied forces less the
    bias, with the end-effector body's Cartesian ``wrench`` (at its centre of mass, as
    ``xfrc_applied`` is) mapped to joint space by that one body's Jacobian (`mjx.apply_ft`,
    which ``xfrc_accumulate`` runs for every body, here for the one static body)."""
    applied = d.qfrc_applied
    if wrench is not None:
        applied = applied + mjx.apply_ft(
            mx, d, wrench[:3], wrench[3:], d.xipos[plant.body], plant.body
        )
    return d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + applied


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class _PhysicsState:
    qpos: jax.Array
    qvel: jax.Array
    time: jax.Array
    warmstart: jax.Array | None

    @classmethod
    def of(cls, d, has_constraints: bool) -> _PhysicsState:
        """What the next step needs of ``d``; the solver's warm start only where it runs."""
        warmstart = d.qacc_warmstart if has_constraints else None
        return cls(qpos=d.qpos, qvel=d.qvel, time=d.time, warmstart=warmstart)


class Plant:
    """A model prepared for MJX: the device model, its initial data and the static facts."""

    def __init__(self, model: mujoco.MjModel, joint_limits: str = "off"):
        if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
            raise BioimpError(
                "model.opt.integrator: the MJX backend runs the Euler integrator; set "
                'integrator="Euler" in the MJCF <option> (the C backend also runs "implicit" '
                'and "implicitfast")'
            )
        self.q_range = joint_range(model)
        model = physics_model(model, joint_limits)
        self.model = model
        self.mx = mjx.put_model(model)
        self.limits = robots.torque_limits(model)
        self.site = robots.end_effector_site(model)
        self.body = None if self.site is None else int(model.site_bodyid[self.site])
        self.timestep = self.mx.opt.timestep
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        self.d0 = mjx.put_data(model, data)
        # MJX sizes its constraint rows statically (every limited joint has one, active or not)
        self.has_constraints = self.d0._impl.efc_J.size > 0
        # the implicit-damping solve of Euler done here, unrolled, for small arms (see
        # `_physics_step`; `SimOptions.damping_solve="mjx"` keeps MJX's own)
        self.mx_advance = None
        implicit_damping = np.any(model.dof_damping > 0) and not (
            model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_EULERDAMP
        )
        if implicit_damping and model.nv <= _linalg.UNROLL_MAX_N:
            opt = self.mx.opt
            self.mx_advance = self.mx.replace(
                opt=opt.replace(
                    disableflags=opt.disableflags | mjx.DisableBit.EULERDAMP
                )
            )

    def physics(self, plant_params, dtype, opts: SimOptions) -> _Physics:
        """One configuration's physics for `bioimp.sim._loop.rollout` (``dtype`` is the
        device model's own)."""
        return _Physics(self, plant_params, opts)


def rollout(
    plant: Plant,
    opts: SimOptions,
    gains,
    reference,
    force=None,
    force_weights=None,
    plant_params=None,
):
    """One closed-loop run from rest at the reference's start. Pure; vmap it over ``gains``.

    Every matrix product in the loop (MJX's kinematics and dynamics included, and their
    transposes under `jax.grad`) is traced at ``MATMUL_PRECISION``: JAX's default lets a GPU
    compute float32 products in TF32 (operands rounded to 10-bit mantissas, ~5e-4 relative),
    an error that would enter the mass matrix and the end-effector pose at every step. On a GPU
    MJX's static tree indexing is traced as slices rather than gathers (`_mjx_static_index`: the
    same values, far fewer scatter kernels in the reverse pass).

    The arguments and the result are `bioimp.sim._loop.rollout`'s, with ``plant`` this
    backend's `Plant`.
    """
    with (
        jax.default_matmul_precision(MATMUL_PRECISION),
        _mjx_static_index.patched(opts.static_indexing),
    ):
        return _loop.rollout(
            plant, opts, gains, reference, force, force_weights, plant_params
        )


class _Physics:
    """One configuration's MJX physics for `bioimp.sim._loop.rollout`: the state is
    `_PhysicsState`, and each step starts from the nominal data with it (as mj_step1 would)."""

    def __init__(self, plant: Plant, plant_params, opts: SimOptions):
        self.plant = plant
        self.plant_params = plant_params
        self.damping_solve = opts.damping_solve
        if plant_params is None:
            self.mx_plant, self.mx_advance = plant.mx, plant.mx_advance
        else:
            self.mx_plant, self.mx_advance = plant_model(plant, plant_params)

    def initial(self, q0) -> _PhysicsState:
        # The scan carries only the state the next step needs, not MJX's whole Data: the
        # position, velocity, time, and the solver's warm start where a constraint solver runs.
        # Everything else in Data is recomputed from them at the start of each step.
        d0 = self.plant.d0
        return _PhysicsState.of(
            d0.replace(qpos=jnp.asarray(q0, d0.qpos.dtype)), self.plant.has_constraints
        )

    def observe(self, physics: _PhysicsState, compensation: str) -> Observation:
        plant, mx_plant = self.plant, self.mx_plant
        d = plant.d0.replace(qpos=physics.qpos, qvel=physics.qvel, time=physics.time)
        if plant.has_constraints:
            d = d.replace(qacc_warmstart=physics.warmstart)
        d = mjx.fwd_velocity(mx_plant, mjx.fwd_position(mx_plant, d))
        mx = plant.mx
        if self.plant_params is not None:  # the controller knows only the nominal model
            comp = _nominal_compensation(mx, d, compensation)
        elif compensation == "bias":
            comp = d.qfrc_bias
        elif compensation == "gravity":
            comp = _bias_force(mx, d, velocity=False)
        else:
            comp = jnp.zeros_like(d.qfrc_bias)
        site, body = plant.site, plant.body
        return Observation(
            q=d.qpos,
            q_dot=d.qvel,
            compensation=comp,
            site_pos=None if site is None else d.site_xpos[site],
            body_com=None if body is None else d.xipos[body],
            aux=d,
        )

    def advance(self, obs: Observation, tau, wrench, qfrc):
        d = obs.aux
        d = _physics_step(
            self.plant,
            self.mx_plant,
            self.mx_advance,
            d,
            tau.astype(d.ctrl.dtype),
            wrench,
            qfrc,
            self.damping_solve,
        )
        return _PhysicsState.of(d, self.plant.has_constraints), d.qpos, d.qvel


def batched(
    plant: Plant,
    opts: SimOptions,
    batch_ndim: int,
    reference_axes,
    weights_axis,
    plant_axis=None,
):
    """`rollout` vmapped over ``batch_ndim`` leading axes of the gains.

    ``reference_axes`` is None (one reference for the batch) or a `bioimp.dmp.DMPParams` of 0/None
    saying which of its leaves (goal, tau) carry the batch axes too; ``weights_axis`` is 0 when each
    configuration has its own force mix, else None; ``plant_axis`` is 0 when each configuration
    has its own plant (`PlantParams`, vmapped inputs of the one program), else None. The force
    profiles are always shared.
    """
    fn = lambda gains, reference, force, weights, plant_params: rollout(
        plant, opts, gains, reference, force, weights, plant_params
    )
    return _loop.vmapped(fn, batch_ndim, reference_axes, weights_axis, plant_axis)


def static_indexing(mode: str = "auto") -> str:
    """``"slices"`` or ``"gathers"``: how a rollout traced now with ``mode`` indexes MJX's tree
    (`_mjx_static_index`)."""
    return "slices" if _mjx_static_index.wanted(mode) else "gathers"
