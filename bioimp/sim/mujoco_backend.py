"""The MuJoCo C backend: `mujoco.batch.Batch` steps every configuration on a thread pool.

For CPU-only users, and the oracle the MJX path is tested against. Each control step evaluates the
same controller (`bioimp.sim._control.command`, the law of `bioimp.adaptation`) in numpy over the
whole batch, writes the motor torques, and advances every simulation by one ``mj_step``, asking the
batch for the position and velocity stages at the new state (as ``mj_step1`` would) so that the next
controller evaluation sees the current ``qfrc_bias`` and end-effector pose. The arithmetic is
float64 throughout.
"""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from bioimp import adaptation, metrics, robots
from bioimp.errors import BioimpError
from bioimp.sim._control import TRACE_FIELDS, account, command, wrench_at_site
from bioimp.sim._model import joint_range, physics_model
from bioimp.sim._options import SimOptions
from bioimp.sim._plant import FRICTION_VELOCITY

VEL_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)


def rollout(
    model: mujoco.MjModel,
    opts: SimOptions,
    gains: adaptation.Gains,
    x_r: np.ndarray,
    x_r_dot: np.ndarray,
    force: np.ndarray | None = None,
    force_weights: np.ndarray | None = None,
    nthread: int = 0,
    plant=None,
):
    """Run a batch of configurations (the gains' single leading axis) against one reference.

    Args:
      model: the robot.
      opts: static options (``opts.n_steps`` rows of ``x_r`` are used).
      gains: `Gains` with shape (B,) scalars and (B, n) per-joint fields.
      x_r, x_r_dot: (n_steps, n) reference angles (rad) and velocities (rad/s) shared by the
        batch, or (n_steps, B, n) one per configuration.
      force: None or (n_steps, K, 6) world-frame wrench profiles at the end-effector site.
      force_weights: None (each profile at weight 1), (K,) or (B, K) weights of their mix.
      nthread: threads for the batch (0: all CPUs).
      plant: None, or (B,)-batched `bioimp.sim._plant.PlantParams`: each simulation steps with
        its own masses, inertias, damping, armature and friction (the batch's per-simulation
        model fields, their derived constants recomputed), while the compensation is the
        nominal model's at the measured state (a second batch of ``model``).

    Returns:
      ``(metrics, traces)`` as numpy arrays, with the layout of `bioimp.sim.mjx_backend.rollout`.
    """
    g = adaptation.Gains(
        **{k: np.asarray(v, np.float64) for k, v in vars(gains).items()}
    )
    n_sim = g.batch_shape[0]
    q_range = joint_range(model)
    model = physics_model(model, opts.joint_limits)
    sims = mj_batch.Batch(model, nsim=n_sim, nthread=nthread, persistent=True)
    gravity = nominal = friction = None
    if plant is not None:
        for name in (
            "body_mass",
            "body_inertia",
            "body_ipos",
            "dof_damping",
            "dof_armature",
        ):
            sims.expand(name)[:] = getattr(plant, name)
        sims.set_const()  # subtree masses and the other constants the masses feed
        friction = np.asarray(plant.friction, np.float64)
        qfrc_applied = sims.bind("qfrc_applied")
        if opts.compensation != "none":
            nominal = mj_batch.Batch(
                model, nsim=n_sim, nthread=nthread, persistent=True
            )
    elif opts.compensation == "gravity":
        gravity = mj_batch.Batch(model, nsim=n_sim, nthread=nthread, persistent=True)
    sims.reset()
    sims.qpos[:] = x_r[0]  # (n,) or (B, n)
    sims.qvel[:] = 0.0
    sims.forward(stage=VEL_STAGE)
    qpos, qvel, ctrl = sims.bind("qpos"), sims.bind("qvel"), sims.bind("ctrl")
    bias = sims.bind("qfrc_bias")
    site = robots.end_effector_site(model)
    if force is not None:
        if site is None:
            raise BioimpError("force: the model has no site to apply it at")
        body = int(model.site_bodyid[site])
        xfrc = sims.bind("xfrc_applied")
        site_xpos, xipos = sims.bind("site_xpos"), sims.bind("xipos")
        mix = np.ones(force.shape[1]) if force_weights is None else force_weights
    limits = robots.torque_limits(model)
    adapt = adaptation.AdaptState(k=g.k_init.copy(), u=g.u_init.copy())
    acc = metrics.init(g.alpha, np)
    every = opts.trace_every
    records = {name: [] for name in TRACE_FIELDS} if every else None
    for i in range(opts.n_steps):
        q, q_dot = qpos.copy(), qvel.copy()
        if nominal is not None:  # the controller knows only the nominal model
            nominal.qpos[:] = q
            nominal.qvel[:] = q_dot if opts.compensation == "bias" else 0.0
            nominal.forward(stage=VEL_STAGE)
            comp = nominal.bind("qfrc_bias")
        elif plant is not None:
            comp = 0.0
        elif opts.compensation == "bias":
            comp = bias
        elif opts.compensation == "gravity":
            gravity.qpos[:] = q
            gravity.qvel[:] = 0.0
            gravity.forward(stage=VEL_STAGE)
            comp = gravity.bind("qfrc_bias")
        else:
            comp = 0.0
        cmd = command(
            g, adapt, q, q_dot, x_r[i], x_r_dot[i], comp, limits, opts.law, np
        )
        adapt = cmd.adapt
        ctrl[:] = cmd.tau
        if friction is not None:
            qfrc_applied[:] = -friction * np.tanh(q_dot / FRICTION_VELOCITY)
        if force is not None:
            xfrc[:, body] = wrench_at_site(
                mix @ force[i], site_xpos[:, site], xipos[:, body], np
            )
        sims.step(stage=VEL_STAGE)
        acc, record = account(
            acc,
            cmd,
            q=q,
            q_dot=q_dot,
            x_r=x_r[i],
            x_r_dot=x_r_dot[i],
            q_next=qpos,
            q_dot_next=qvel,
            limits=limits,
            opts=opts,
            q_range=q_range,
            xp=np,
            record=bool(every) and i % every == 0,
        )
        if record is not None:
            for name, value in record.items():
                records[name].append(np.array(value))
    traces = (
        None
        if records is None
        else {k: np.stack(v, axis=1) for k, v in records.items()}
    )
    return metrics.finalize(acc, np), traces
