"""The host's CPU rows: the C backend beside MuJoCo's own threaded rollout (`ceiling_rows`), the
loop a user would otherwise write (`naive_row`: one configuration, a Python loop over
``mj_step1`` / law / ``mj_step2``) and the C engine alone (`physics_row`, `engine_row`)."""

from __future__ import annotations

import os
import time

import mujoco
import numpy as np
from mujoco import batch as mj_batch
from mujoco import rollout as mj_rollout

from bioimp import adaptation, dmp, robots, sim
from bioimp.bench._workload import gains
from bioimp.bench.row import Row
from bioimp.bench.sizes import CEILING_REPS
from bioimp.bench.timing import check_not_diverged


def naive_row(model, params, steps: int) -> Row:
    """One configuration in a plain Python loop over MuJoCo C, with the same law.

    Args:
      model: the robot.
      params: the DMP reference.
      steps: control steps.

    Returns:
      A ``naive`` forward row (batch 1).
    """
    x_r, x_r_dot = (
        np.asarray(a, float) for a in dmp.rollout(params, steps, model.opt.timestep)
    )
    g = adaptation.Gains(
        **{k: np.asarray(v, float)[0] for k, v in vars(gains(model.nu, 1)).items()}
    )
    data = mujoco.MjData(model)
    data.qpos[:] = x_r[0]
    limits = robots.torque_limits(model)
    state = adaptation.initial_state(g)
    t0 = time.perf_counter()
    for i in range(steps):
        mujoco.mj_step1(model, data)
        e = x_r[i] - data.qpos
        e_dot = x_r_dot[i] - data.qvel
        state, tau_c, _ = adaptation.update(g, state, e, e_dot, xp=np)
        data.ctrl[:] = np.clip(data.qfrc_bias + tau_c, limits[:, 0], limits[:, 1])
        mujoco.mj_step2(model, data)
    return Row.timed("naive", "forward", 1, steps, time.perf_counter() - t0)


def physics_row(model, batch: int, steps: int) -> Row:
    """The C engine alone: the batch stepped with zero torque and no controller.

    The ceiling of the ``mujoco`` backend on this machine: its closed loop adds the numpy law
    and the metrics to exactly these `mujoco.batch` steps.

    Args:
      model: the robot.
      batch: simulations.
      steps: physics steps.

    Returns:
      A ``physics`` forward row.
    """
    sims = mj_batch.Batch(sim.physics_model(model, "off"), nsim=batch, persistent=True)
    sims.reset(keyframe=0)
    stage = int(mujoco.mjtStage.mjSTAGE_VEL)
    sims.step(stage=stage)
    t0 = time.perf_counter()
    for _ in range(steps):
        sims.step(stage=stage)
    return Row.timed("physics", "forward", batch, steps, time.perf_counter() - t0)


def engine_row(model, params, batch: int, steps: int) -> Row:
    """MuJoCo's own threaded rollout (`mujoco.rollout`) of the batch with zero controls.

    The ceiling the ``mujoco`` backend is measured against: the same physics model, batch and
    start (the reference's first posture, at rest) on all of this host's CPUs, with no
    controller and nothing computed between MuJoCo's steps.

    Args:
      model: the robot.
      params: the DMP reference (its first posture is the start).
      batch: simulations.
      steps: physics steps.

    Returns:
      A ``rollout`` forward row.
    """
    physics = sim.physics_model(model, "off")
    datas = [mujoco.MjData(physics) for _ in range(os.cpu_count() or 1)]
    start = mujoco.MjData(physics)
    start.qpos[:] = np.asarray(dmp.rollout(params, 1, model.opt.timestep)[0])[0]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty(mujoco.mj_stateSize(physics, spec))
    mujoco.mj_getState(physics, start, state, spec)
    state = np.tile(state, (batch, 1))
    control = np.zeros((batch, steps, physics.nu))
    t0 = time.perf_counter()
    mj_rollout.rollout(physics, datas, state, control)
    return Row.timed("rollout", "forward", batch, steps, time.perf_counter() - t0)


def ceiling_rows(model, params, batch: int, steps: int, reps: int = CEILING_REPS):
    """The ``mujoco`` backend beside MuJoCo's own rollout (`engine_row`), timed in turns.

    The two alternate ``reps`` times after one untimed call each, so that a noisy host slows
    both alike; each row's run time is its median, and the ``mujoco`` row's ``of_rollout`` is
    the median over the turns of its rate over the rollout's.

    Args:
      model: the robot.
      params: the DMP reference.
      batch: configurations.
      steps: control steps.
      reps: timed turns.

    Returns:
      ``[mujoco row, rollout row]``.
    """
    g = gains(model.nu, batch)
    run = lambda: sim.simulate(model, params, g, n_steps=steps, backend="mujoco")
    t0 = time.perf_counter()
    check_not_diverged(run().metrics)
    first = time.perf_counter() - t0
    engine_row(model, params, batch, steps)
    ours, theirs = [], []
    for _ in range(reps):
        t0 = time.perf_counter()
        run()
        ours.append(time.perf_counter() - t0)
        theirs.append(engine_row(model, params, batch, steps).run_s)
    ratio = float(np.median(np.asarray(theirs) / np.asarray(ours)))
    run_s, engine_s = float(np.median(ours)), float(np.median(theirs))
    return [
        Row.timed(
            "mujoco",
            "forward",
            batch,
            steps,
            run_s,
            max(first - run_s, 0.0),
            runs_s=ours,
            of_rollout=ratio,
        ),
        Row.timed("rollout", "forward", batch, steps, engine_s, runs_s=theirs),
    ]
