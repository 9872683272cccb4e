"""What the benchmark measures: the model, the DMP reference, the gains and the two programs.

The workload is the built-in Baxter left arm at 2000 Hz following a DMP fitted to a 3 s reach
with a detour that moves every joint, under the pouring gains (paper Sec. 4.1) with their
stiffness rate scaled per configuration. The programs are a JAX backend's forward run (its
metrics) and `jax.grad` of the mean score a gain fit would minimise.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import mujoco
import numpy as np

from bioimp import adaptation, demos, dmp, robots, sim

ROBOT = "baxter_left"
DEMO_SECONDS = 3.0
REACH = (
    0.6,
    0.3,
    -0.4,
    0.5,
    0.3,
    -0.4,
    0.8,
)  # rad, a reach that moves every Baxter joint
DETOUR = 0.2  # rad, the demonstration's detour amplitude
LOSS_EFFORT_WEIGHT = 1e-3


class Workload(NamedTuple):
    """The benchmark's inputs to `bioimp.simulate`.

    Attributes:
      model: the robot.
      params: the fitted DMP reference.
      gains: a batch of gains around the pouring set.
    """

    model: mujoco.MjModel
    params: dmp.DMPParams
    gains: adaptation.Gains


def reference() -> tuple[mujoco.MjModel, dmp.DMPParams]:
    """The model and the DMP fitted to the reach from its home keyframe.

    Returns:
      ``(model, params)``.
    """
    model = robots.load(ROBOT)
    dt = float(model.opt.timestep)
    start = np.asarray(model.key_qpos[0])
    demo = demos.reach_with_detour(
        start, start + np.asarray(REACH), DEMO_SECONDS, dt, amplitude=DETOUR
    )
    return model, dmp.fit(demo, dt)


def gains(n_joints: int, batch: int, seed: int = 0) -> adaptation.Gains:
    """Pouring gains (Sec. 4.1) with beta scaled by U(0.5, 2) and pi drawn from U(1, 1.4).

    Args:
      n_joints: joints of the model.
      batch: configurations.
      seed: the draw's seed.

    Returns:
      `bioimp.adaptation.Gains` with a leading batch axis.
    """
    rng = np.random.default_rng(seed)
    pour = adaptation.PAPER_GAINS["pouring"]
    scale = rng.uniform(0.5, 2.0, (batch, 1))
    return adaptation.make(
        n_joints,
        **{
            **pour,
            "beta": np.asarray(pour["beta"]) * scale,
            "pi": rng.uniform(1, 1.4, batch),
        },
    )


def workload(batch: int, seed: int = 0) -> Workload:
    """The model, the DMP reference and ``batch`` gain configurations.

    Args:
      batch: configurations.
      seed: the gains' seed.

    Returns:
      A `Workload` (unpacks as ``model, params, gains``).
    """
    model, params = reference()
    return Workload(model, params, gains(model.nu, batch, seed))


def loss(model, params, steps: int, backend: str = "mjx", **options):
    """The scalar a gain fit would minimise: mean tracking RMSE plus weighted mean effort.

    Args:
      model: the robot.
      params: the DMP reference.
      steps: control steps.
      backend: the JAX backend (`bioimp.sim.JAX_BACKENDS`).
      **options: extra `bioimp.simulate` options.

    Returns:
      A function of the gains to a scalar (differentiable).
    """

    def score(g):
        m = sim.simulate(
            model, params, g, n_steps=steps, backend=backend, **options
        ).metrics
        return jax.numpy.mean(m["rmse"]) + LOSS_EFFORT_WEIGHT * jax.numpy.mean(
            m["effort"]
        )

    return score


def forward_fn(model, params, steps: int, backend: str = "mjx", **options):
    """The compiled forward run of a JAX backend: gains -> metrics.

    Args:
      model: the robot.
      params: the DMP reference.
      steps: control steps.
      backend: the JAX backend (`bioimp.sim.JAX_BACKENDS`).
      **options: extra `bioimp.simulate` options.

    Returns:
      A `jax.jit`-wrapped function of the gains.
    """
    return jax.jit(
        lambda g: (
            sim.simulate(
                model, params, g, n_steps=steps, backend=backend, **options
            ).metrics
        )
    )


def gradient_fn(model, params, steps: int, backend: str = "mjx", **options):
    """The compiled gradient of `loss` with respect to every gain.

    Args:
      model: the robot.
      params: the DMP reference.
      steps: control steps.
      backend: the JAX backend (`bioimp.sim.JAX_BACKENDS`).
      **options: extra `bioimp.simulate` options.

    Returns:
      A `jax.jit`-wrapped function of the gains to gains-shaped gradients.
    """
    return jax.jit(jax.grad(loss(model, params, steps, backend, **options)))
