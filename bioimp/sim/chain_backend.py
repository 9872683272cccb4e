"""The chain backend: the closed loop of `bioimp.sim._loop` on the serial-chain dynamics of
`bioimp.sim._chain`, written directly in JAX.

For models that are a serial chain of hinge joints without contacts (`check_model`): the
built-in arms and users' MJCF of that shape. Its physics step is MuJoCo's for such a model,
in the order ``mj_step`` runs it: the kinematics at the current state (so the controller sees
the end-effector pose and the nominal model's bias force at the measured state), the actuator
force of the motors, the passive (joint damping), applied (the plant's smooth friction) and
end-effector wrench forces less the bias force, and the Euler integrator with implicit joint
damping. No MJX call runs inside the step: each quantity is a few scalar operations per joint,
vectorised over the batch by `jax.vmap`, which keeps the compiled loop body to a few kernels.

Differentiable like the MJX backend (`jax.grad`, `jax.jvp`, the same checkpointing and
truncation options), in float32 or float64 (JAX's precision). MuJoCo's joint-limit
constraints (``joint_limits="on"``) are not simulated here: they are refused by name (the MJX
and C backends run them). ``static_indexing`` and ``damping_solve`` concern MJX's passes and
have no effect here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from bioimp import robots
from bioimp.errors import BioimpError
from bioimp.sim import _chain, _loop
from bioimp.sim._loop import Observation
from bioimp.sim._model import joint_range, physics_model
from bioimp.sim._options import SimOptions

# true float32 products on every device, as the MJX backend (`mjx_backend.MATMUL_PRECISION`):
# the force profiles' mix is a product, which a GPU would otherwise round to TF32
MATMUL_PRECISION = "highest"


def _physics_model(model: mujoco.MjModel) -> mujoco.MjModel:
    """The model the chain steps (`physics_model` without joint limits), checked."""
    if model.opt.integrator != mujoco.mjtIntegrator.mjINT_EULER:
        raise BioimpError(
            "model.opt.integrator: the chain backend runs the Euler integrator; set "
            'integrator="Euler" in the MJCF <option> (the C backend also runs "implicit" '
            'and "implicitfast")'
        )
    return physics_model(model, "off")


def check_model(model: mujoco.MjModel) -> None:
    """Raise `BioimpError` (naming the first body or joint that breaks the chain, or the
    option) unless the chain backend runs ``model``."""
    _chain.from_model(_physics_model(model))


class _Physics:
    """One configuration's chain physics for `bioimp.sim._loop.rollout`; the state is the pair
    (qpos, qvel)."""

    def __init__(self, plant: Plant, plant_params, dtype):
        self.plant = plant
        self.dtype = dtype
        self.nominal = _chain.nominal_params(plant.chain, dtype)
        self.has_plant = plant_params is not None
        self.params = (
            self.nominal
            if plant_params is None
            else jax.tree_util.tree_map(
                lambda a: jnp.asarray(a, dtype), _chain.params_of(plant_params)
            )
        )

    def initial(self, q0):
        q0 = jnp.asarray(q0, self.dtype)
        return (q0, jnp.zeros_like(q0))

    def observe(self, state, compensation: str) -> Observation:
        chain = self.plant.chain
        q, qvel = state
        kin = _chain.kinematics(chain, q)
        # the controller knows only the nominal model: its bias force on the plant's measured
        # state (the kinematics are shared, `bioimp.sim._plant`)
        if compensation == "none":
            comp = jnp.zeros_like(qvel)
        else:
            comp = _chain.bias_force(
                chain, self.nominal, kin, qvel, velocity=compensation == "bias"
            )
        has_site = chain.ee_body is not None
        return Observation(
            q=q,
            q_dot=qvel,
            compensation=comp,
            site_pos=kin.site_xpos if has_site else None,
            body_com=(
                _chain.body_com(chain, self.params, kin, chain.ee_body)
                if has_site
                else None
            ),
            aux=(kin, comp if compensation == "bias" and not self.has_plant else None),
        )

    def advance(self, obs: Observation, tau, wrench, qfrc):
        chain, params, plant = self.plant.chain, self.params, self.plant
        kin, bias = obs.aux
        q, qvel = obs.q, obs.q_dot
        # the plant's own bias force (where the plant is the nominal model, the compensation's)
        if bias is None:
            bias = _chain.bias_force(chain, params, kin, qvel)
        m = _chain.mass_matrix(chain, params, kin)
        # the motors (`bioimp.robots`: one per joint, in joint order): MuJoCo's actuation, its
        # constants in the run's dtype
        const = lambda a: jnp.asarray(a, self.dtype)
        ctrl = jnp.clip(
            tau.astype(self.dtype), const(plant.ctrl_lo), const(plant.ctrl_hi)
        )
        force = jnp.clip(
            const(plant.gain) * ctrl, const(plant.force_lo), const(plant.force_hi)
        )
        actuator = const(plant.gear) * force
        smooth = _chain.passive_force(chain, params, qvel) - bias
        if qfrc is not None:
            smooth = smooth + qfrc
        smooth = smooth + actuator
        if wrench is not None:
            smooth = smooth + _chain.wrench_force(chain, params, kin, wrench)
        q_next, qvel_next = _chain.euler(chain, params, m, q, qvel, smooth)
        return (q_next, qvel_next), q_next, qvel_next


class Plant:
    """A model prepared for the chain backend: its `bioimp.sim._chain.Chain` and the static
    facts of the closed loop."""

    def __init__(self, model: mujoco.MjModel, joint_limits: str = "off"):
        if joint_limits == "on":
            raise BioimpError(
                'joint_limits: "on" (MuJoCo\'s joint-limit constraints) runs on the "mjx" '
                'and "mujoco" backends only; the "chain" backend simulates without them: give '
                'joint_limits="off" (the out_of_range metric flags a run that leaves the '
                'range) or backend="mjx"'
            )
        self.q_range = joint_range(model)
        model = _physics_model(model)
        self.chain = _chain.from_model(model)
        self.limits = robots.torque_limits(model)
        self.site = robots.end_effector_site(model)
        self.timestep = float(model.opt.timestep)
        # MuJoCo's motor: ctrl clamped to its range, force = gain ctrl clamped to its range,
        # applied at the joint through the gear
        nu = model.nu
        inf = np.full(nu, np.inf)
        clamped = not (model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CLAMPCTRL)
        ctrl_on = np.asarray(model.actuator_ctrllimited, bool) & clamped
        force_on = np.asarray(model.actuator_forcelimited, bool)
        ctrl, frc = (
            np.asarray(model.actuator_ctrlrange),
            np.asarray(model.actuator_forcerange),
        )
        self.ctrl_lo = np.where(ctrl_on, ctrl[:, 0], -inf)
        self.ctrl_hi = np.where(ctrl_on, ctrl[:, 1], inf)
        self.force_lo = np.where(force_on, frc[:, 0], -inf)
        self.force_hi = np.where(force_on, frc[:, 1], inf)
        self.gain = np.array(model.actuator_gainprm[:, 0], float)
        self.gear = np.array(model.actuator_gear[:, 0], float)

    def physics(self, plant_params, dtype, opts: SimOptions) -> _Physics:
        """One configuration's physics for `bioimp.sim._loop.rollout`, in ``dtype``."""
        return _Physics(self, plant_params, dtype)


def rollout(
    plant: Plant,
    opts: SimOptions,
    gains,
    reference,
    force=None,
    force_weights=None,
    plant_params=None,
):
    """One closed-loop run from rest at the reference's start (`bioimp.sim._loop.rollout`).
    Pure; vmap it over ``gains``.

    Args:
      plant: the prepared model.
      opts: static options.
      gains: `bioimp.adaptation.Gains` without a batch prefix.
      reference: a `bioimp.dmp.DMPParams` or a pair (x_r, x_r_dot) of (n_steps, n) arrays.
      force: None or (n_steps, K, 6) world-frame wrench profiles at the end-effector site.
      force_weights: None (each profile at weight 1) or (K,) weights of the profiles' mix.
      plant_params: None (the nominal model), or the simulated arm's unbatched
        `bioimp.sim._plant.PlantParams`.

    Returns:
      ``(metrics, traces)`` as `bioimp.sim._loop.rollout`.
    """
    with jax.default_matmul_precision(MATMUL_PRECISION):
        return _loop.rollout(
            plant, opts, gains, reference, force, force_weights, plant_params
        )


def batched(
    plant: Plant,
    opts: SimOptions,
    batch_ndim: int,
    reference_axes,
    weights_axis,
    plant_axis=None,
):
    """`rollout` vmapped over ``batch_ndim`` leading axes of the gains (the axes as in
    `bioimp.sim._loop.vmapped`)."""
    fn = lambda gains, reference, force, weights, plant_params: rollout(
        plant, opts, gains, reference, force, weights, plant_params
    )
    return _loop.vmapped(fn, batch_ndim, reference_axes, weights_axis, plant_axis)
