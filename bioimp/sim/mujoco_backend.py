"""The MuJoCo C backend: every configuration its own MuJoCo simulation, on all CPU cores.

For CPU-only users, and the oracle the MJX path is tested against. Two engines run the same
closed loop in float64:

- ``"compiled"`` (the default): `bioimp.sim._compiled`, each simulation's control steps in one
  numba-compiled loop between ``mj_step1`` and ``mj_step2``, the simulations spread over
  threads as `mujoco.rollout` spreads its own.
- ``"numpy"``: the controller (`bioimp.sim._control.command`, the law of `bioimp.adaptation`)
  evaluated in numpy over the whole batch once per control step, between steps of a
  `mujoco.batch.Batch`, which advances every simulation by one ``mj_step`` and computes the
  position and velocity stages at the new state (as ``mj_step1`` would), so that the next
  controller evaluation sees the current ``qfrc_bias`` and end-effector pose. It runs where numba
  cannot, and is what the compiled loop is tested against.
"""

from __future__ import annotations

import contextlib
import functools
import threading
import warnings

import mujoco
import numpy as np
from mujoco import batch as mj_batch

from bioimp import _checks, adaptation, metrics, robots
from bioimp.errors import BioimpError
from bioimp.sim._control import TRACE_FIELDS, account, command, wrench_at_site
from bioimp.sim._model import joint_range, physics_model
from bioimp.sim._options import SimOptions
from bioimp.sim._plant import FRICTION_VELOCITY

VEL_STAGE = int(mujoco.mjtStage.mjSTAGE_VEL)
ENGINES = ("compiled", "numpy")


@functools.cache
def _compiled_loop():
    """`bioimp.sim._compiled`, or None (with a warning, once) where it cannot run here."""
    try:
        from bioimp.sim import _compiled

        _compiled.function_addresses()
    except (ImportError, OSError, AttributeError) as err:
        warnings.warn(
            f"the compiled MuJoCo loop is unavailable ({err}); the C backend runs its numpy "
            "loop, several times slower",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    return _compiled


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
    engine: str = "compiled",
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
      engine: ``"compiled"`` (`bioimp.sim._compiled`: each simulation's steps in one compiled
        loop around MuJoCo's C step; numpy's loop where numba cannot run, with a warning) or
        ``"numpy"`` (the loop below: the controller in numpy over the batch, once per step).

    Returns:
      ``(metrics, traces)`` as numpy arrays, with the layout of `bioimp.sim.mjx_backend.rollout`.
    """
    g = adaptation.Gains(
        **{k: np.asarray(v, np.float64) for k, v in vars(gains).items()}
    )
    _checks.choice(engine, ENGINES, "engine")
    if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
        raise BioimpError(
            "model.opt.integrator: the C backend steps around the controller with mj_step1 and "
            "mj_step2, which integrate Euler, implicit and implicitfast but run RK4 as Euler; "
            'set integrator="Euler" (or "implicit", "implicitfast") in the MJCF <option>'
        )
    q_range = joint_range(model)
    model = physics_model(model, opts.joint_limits)
    site = robots.end_effector_site(model)
    if force is not None and site is None:
        raise BioimpError("force: the model has no site to apply it at")
    limits = robots.torque_limits(model)
    args = (model, opts, g, x_r, x_r_dot, force, force_weights, nthread, plant)
    context = dict(q_range=q_range, limits=limits, site=site)
    with _no_log_file():
        if engine == "compiled":
            loop = _compiled_loop()
            if loop is not None:
                acc, traces = loop.rollout(*args, **context)
                return metrics.finalize(acc, np), traces
        return _numpy_loop(*args, **context)


class _LogState:
    """The log setting `_no_log_file` replaced, kept while any C run is inside it: runs from
    several Python threads overlap, and the last one out restores the setting the first one in
    found (each restoring its own copy would leave the quiet setting behind)."""

    lock = threading.Lock()
    depth = 0
    saved = None


@contextlib.contextmanager
def _no_log_file():
    """MuJoCo's warnings (an unstable simulation's "Nan, Inf or huge value in QACC") go to the
    console only while the C engine runs here: by default MuJoCo also appends them to
    MUJOCO_LOG.TXT in the current directory, outside any output directory. A run that
    diverges says so in its ``diverged`` metric. The user's own setting comes back once the
    last of the runs in progress (in any thread) ends."""
    config = getattr(mujoco, "MjLogConfig", None)
    if config is None:  # a MuJoCo without the logging configuration: its default
        yield
        return
    with _LogState.lock:
        if _LogState.depth == 0:
            _LogState.saved = config.get()
            quiet = config.get()
            quiet.logto_file = False
            quiet.set()
        _LogState.depth += 1
    try:
        yield
    finally:
        with _LogState.lock:
            _LogState.depth -= 1
            if _LogState.depth == 0:
                _LogState.saved.set()
                _LogState.saved = None


def _numpy_loop(
    model,
    opts,
    g,
    x_r,
    x_r_dot,
    force,
    force_weights,
    nthread,
    plant,
    *,
    q_range,
    limits,
    site,
):
    """`rollout`'s ``"numpy"`` engine, on the physics model with float64 gains."""
    n_sim = g.batch_shape[0]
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
    if force is not None:
        body = int(model.site_bodyid[site])
        xfrc = sims.bind("xfrc_applied")
        site_xpos, xipos = sims.bind("site_xpos"), sims.bind("xipos")
        mix = np.ones(force.shape[1]) if force_weights is None else force_weights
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
        # a diverged run's overflow: it is flagged and its metrics are NaN
        with np.errstate(over="ignore", invalid="ignore"):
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
