"""The chain backend (`bioimp.sim.chain_backend`) held to the MuJoCo C backend: the paper's three
tasks and perturbed plants in float64, its gradients against central differences, what it
refuses, the default backend's choice, and the sweep and fit records of the backend that ran."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bioimp
from bioimp import adaptation, demos, dmp, sim, tasks
from bioimp.errors import BioimpError

from .conftest import fresh_python

# float64 on both sides, the same arithmetic in another order (`bioimp.sim._chain`): 2000 steps
# of a closed loop agree far below this
PARITY_RTOL_F64 = 1e-9
# central differences of a float64 loss at h = 1e-4 (truncation ~h^2, rounding ~1e-16 / h)
GRADIENT_RTOL = 1e-6
TASK_STEPS = 2000

ARM = """
<mujoco>
  <option timestep="0.0005" integrator="Euler"><flag contact="disable"/></option>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.5" armature="0.01"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1.2"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.5"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.8"/>
        <site name="ee" pos="0.25 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-60 60"/>
    <motor joint="elbow" ctrlrange="-40 40"/>
  </actuator>
</mujoco>
"""
# a body with two children: not a serial chain
BRANCHED = """
<mujoco>
  <option timestep="0.0005" integrator="Euler"/>
  <worldbody>
    <body name="base">
      <joint name="a" type="hinge" axis="0 0 1"/>
      <geom type="sphere" size="0.05" mass="1" contype="0" conaffinity="0"/>
      <body name="left" pos="0.2 0 0">
        <joint name="b" type="hinge" axis="0 1 0"/>
        <geom type="sphere" size="0.05" mass="1" contype="0" conaffinity="0"/>
      </body>
      <body name="right" pos="-0.2 0 0">
        <joint name="c" type="hinge" axis="0 1 0"/>
        <geom type="sphere" size="0.05" mass="1" contype="0" conaffinity="0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="a" ctrlrange="-10 10"/>
    <motor joint="b" ctrlrange="-10 10"/>
    <motor joint="c" ctrlrange="-10 10"/>
  </actuator>
</mujoco>
"""


def _load(tmp_path, text, name):
    path = tmp_path / f"{name}.xml"
    path.write_text(text)
    return bioimp.robots.load(path)


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    return _load(tmp_path_factory.mktemp("arm"), ARM, "arm")


def _arm_reference(dtype=np.float64):
    demo = demos.minimum_jerk([0.0, 0.3], [0.4, -0.2], 0.15, 0.0005)
    ref = dmp.fit(demo, 0.0005)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), ref)


def _arm_gains(batch, dtype, seed=0):
    rng = np.random.default_rng(seed)
    return adaptation.make(
        2,
        pi=rng.uniform(0.8, 1.5, batch),
        delta=0.01,
        alpha=rng.uniform(2, 8, (batch, 2)),
        beta=rng.uniform(0.5, 5, (batch, 2)),
        a=0.2,
        b=10.0,
        k_min=5.0,
        k_max=200.0,
        dtype=dtype,
    )


def _assert_close(got, want, rtol, names=None):
    for name in names or want:
        g, w = np.asarray(got[name], float), np.asarray(want[name], float)
        np.testing.assert_allclose(
            g, w, rtol=rtol, atol=rtol * np.abs(w).max(), err_msg=name
        )


@pytest.mark.parametrize("name", ("handover", "sawing"))
def test_the_paper_tasks_match_the_c_backend_in_float64(name):
    """The task's reference and force, its gains and a perturbed set: every metric of the chain
    backend equals the C engine's to 1e-9 over 2000 steps (pouring, with its payload, runs as a
    sweep: `test_a_pouring_sweep_on_chain_matches_c_in_float64_and_records_it`)."""
    task = tasks.get(name)
    model = task.model()
    wrench = task.wrench()
    wrench = None if wrench is None else wrench[:TASK_STEPS]
    with jax.enable_x64(True):
        g = adaptation.make(
            model.nu,
            **{**task.gains, "beta": np.outer([1.0, 1.5], task.gains["beta"])},
            batch_shape=(2,),
            dtype=jnp.float64,
        )
        ref = task.reference()
        if isinstance(ref, dmp.DMPParams):
            ref = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), ref)
        kwargs = dict(n_steps=TASK_STEPS, force=wrench)
        chain = sim.simulate(model, ref, g, backend="chain", **kwargs)
        c = sim.simulate(model, ref, g, backend="mujoco", **kwargs)
    assert chain.backend == "chain" and chain.metrics["rmse"].dtype == jnp.float64
    assert not np.any(np.asarray(c.metrics["diverged"]))
    _assert_close(chain.metrics, c.metrics, PARITY_RTOL_F64)


def test_perturbed_plants_match_the_c_backend_in_float64(arm):
    """Mass scale, damping, armature, friction, payload and centre-of-mass offset, one plant
    per configuration, with a force at the site: the chain backend equals C to 1e-9, and the
    plants change the result."""
    batch, steps = 3, 600
    rng = np.random.default_rng(1)
    perturbed = dict(
        mass_scale=rng.uniform(0.8, 1.25, (batch, arm.nbody)),
        damping=rng.uniform(0.3, 1.5, (batch, arm.nv)),
        armature=rng.uniform(0.01, 0.06, (batch, arm.nv)),
        friction=rng.uniform(0.05, 0.5, (batch, arm.nv)),
        payload_mass=rng.uniform(0.2, 1.0, batch),
        com_offset=rng.uniform(-0.05, 0.05, (batch, 3)),
    )
    force = np.zeros((steps, 3))
    force[:, 2] = 5.0 * np.sin(np.linspace(0.0, 6.0, steps))
    with jax.enable_x64(True):
        ref = _arm_reference()
        g = _arm_gains(batch, jnp.float64)
        plant = sim.plant_params(arm, (batch,), **perturbed)
        kwargs = dict(n_steps=steps, force=force, plant=plant)
        chain = sim.simulate(arm, ref, g, backend="chain", **kwargs).metrics
        c = sim.simulate(arm, ref, g, backend="mujoco", **kwargs).metrics
        nominal = sim.simulate(arm, ref, g, backend="mujoco", n_steps=steps).metrics
    assert np.all(np.abs(c["rmse"] / nominal["rmse"] - 1) > 0.01)  # the plants matter
    _assert_close(chain, c, PARITY_RTOL_F64)


def test_gradients_through_chain_match_central_differences(arm):
    """jax.grad along a gain (beta) and a plant parameter (the mass scale), float64, against
    central differences; jax.jvp gives the same derivative."""
    with jax.enable_x64(True):
        ref = _arm_reference()
        base = _arm_gains(1, jnp.float64, seed=4)
        force = np.zeros((400, 3))
        force[:, 0] = 3.0

        def loss(t):
            g = dataclasses.replace(base, beta=base.beta * (1.0 + t[0]))
            plant = sim.plant_params(
                arm,
                (1,),
                mass_scale=(1.2 + t[1]) * jnp.ones((1, 1)),
                friction=0.1,
                xp=jnp,
                dtype=jnp.float64,
            )
            m = sim.simulate(
                arm, ref, g, n_steps=400, backend="chain", force=force, plant=plant
            ).metrics
            return m["rmse"][0] + 1e-3 * m["effort"][0]

        t0 = jnp.zeros(2)
        grad = np.asarray(jax.grad(loss)(t0))
        h = 1e-4
        fd = [
            (float(loss(t0.at[i].set(h))) - float(loss(t0.at[i].set(-h)))) / (2 * h)
            for i in range(2)
        ]
        _, tangent = jax.jvp(loss, (t0,), (jnp.array([1.0, 0.0]),))
    assert np.all(grad != 0.0)
    np.testing.assert_allclose(grad, fd, rtol=GRADIENT_RTOL)
    np.testing.assert_allclose(float(tangent), grad[0], rtol=1e-12)


def test_joint_limits_on_is_refused_by_name(arm):
    g = _arm_gains(1, jnp.float32)
    with pytest.raises(BioimpError, match='joint_limits: "on".*"chain" backend'):
        sim.simulate(arm, np.zeros(2), g, n_steps=5, backend="chain", joint_limits="on")


def test_a_model_that_is_not_a_chain_is_refused_naming_the_body(tmp_path):
    """The chain backend names the body that branches; the JAX default for that model is MJX."""
    model = _load(tmp_path, BRANCHED, "branched")
    g = adaptation.make(
        3,
        pi=1.0,
        delta=0.01,
        alpha=4.0,
        beta=1.0,
        a=0.2,
        b=10.0,
        k_min=5.0,
        k_max=200.0,
    )
    with pytest.raises(BioimpError, match="body 'right' is a second child of 'base'"):
        sim.simulate(model, np.zeros(3), g, n_steps=5, backend="chain")
    with pytest.raises(BioimpError, match='backend: "chain" does not run this model'):
        sim.check_backend("chain", model)
    assert not sim.is_chain(model)
    assert sim.jax_backend(model) == "mjx"


def test_the_default_backend_is_chain_on_an_accelerator_for_a_chain(
    arm, tmp_path, monkeypatch
):
    """On an accelerator the chain backend where it runs the model, else MJX; on a CPU the C
    engine, which runs the closed loop fastest there (BENCHMARKS.md)."""
    from bioimp import bench
    from bioimp.sweep import spec as sweep_spec

    # the names the specs and the bench check without importing the simulator are its own
    assert sweep_spec.BACKENDS == sim.BACKENDS
    assert sweep_spec.JAX_BACKENDS == sim.JAX_BACKENDS == bench.JAX_BENCH_BACKENDS
    branched = _load(tmp_path, BRANCHED, "branched")
    assert sim.is_chain(arm) and not sim.is_chain(branched)
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert sim.default_backend(arm) == sim.jax_backend(arm) == "chain"
    assert sim.default_backend(branched) == sim.jax_backend(branched) == "mjx"
    # on a CPU: the C engine forward, MJX for derivatives (its programs compile faster there)
    monkeypatch.setattr(jax, "default_backend", lambda: "cpu")
    assert sim.default_backend(arm) == sim.default_backend(branched) == "mujoco"
    assert sim.jax_backend(arm) == sim.jax_backend(branched) == "mjx"


def test_a_pouring_sweep_on_chain_matches_c_in_float64_and_records_it(tmp_path):
    """The pouring task as a sweep runs it, with a payload at the hand per configuration (the
    payload's weight as a profile mixed per configuration), on the chain backend in float64:
    every row equals the C backend's to 1e-9 and the manifest records "chain". A fit takes the
    chain backend by name, and refuses the C engine."""
    from bioimp.fit import FitParam, Problem, loss
    from bioimp.sweep import execute, results
    from bioimp.sweep import spec as sweep_spec

    path = tmp_path / "s.toml"
    path.write_text(
        'name = "chain_pouring"\ntask = "pouring"\ndesign = "grid"\n'
        f"duration = {TASK_STEPS * 0.0005}\n"
        '[axes]\n"beta.scale" = { values = [1.0, 1.5] }\n'
        '"task.payload_mass" = { values = [0.3, 0.8] }\n'
    )
    spec = sweep_spec.load(path)
    rows = {}
    with jax.enable_x64(True):
        for backend in ("chain", "mujoco"):
            out = tmp_path / backend
            manifest = execute.run(spec, out, backend=backend, progress=False)
            assert manifest["backend"] == backend
            on_disk = json.loads((out / "sweep.json").read_text())
            assert on_disk["backend"] == backend
            rows[backend] = results.load(out)
    assert manifest["n_steps"] == TASK_STEPS
    for name in ("rmse", "effort", "max_abs_error", "saturation", "score"):
        got, want = (rows[b][name].to_numpy() for b in ("chain", "mujoco"))
        np.testing.assert_allclose(got, want, rtol=PARITY_RTOL_F64, err_msg=name)
    task = tasks.get("pouring")
    joints = bioimp.robots.joint_names(task.model())
    pi = bioimp.params.parse("pi", joints, "fit")
    fit_params = (FitParam(pi, 0.8, 1.5, "linear"),)
    problem = Problem(task, fit_params, {}, loss.weights({}), 20, backend="chain")
    assert problem.backend == "chain"
    assert Problem(task, fit_params, {}, {}, 20).backend == sim.jax_backend(
        task.model()
    )
    with pytest.raises(BioimpError, match="backend: a fit differentiates"):
        Problem(task, fit_params, {}, {}, 20, backend="mujoco")


LOOPS_HLO = """HloModule m

%fused (p: f32[4]) -> f32[4] {
  %p = f32[4]{0} parameter(0)
  %n = f32[4]{0} negate(%p)
  ROOT %e = f32[4]{0} exponential(%n)
}

%inner (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused
  ROOT %r = (s32[], f32[4]{0}) tuple(%x, %f)
}

%step (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused
  %c = f32[4]{0} copy(%f)
  %s = f32[4]{0} sine(%c)
  %b = f32[4]{0} bitcast(%s)
  %w = (s32[], f32[4]{0}) while(%t), condition=%cond, body=%inner, backend_config={"known_trip_count":{"n":"3"}}
  ROOT %r = (s32[], f32[4]{0}) tuple(%x, %b)
}

%hoisted (t: (s32[], f32[4])) -> (s32[], f32[4]) {
  %t = (s32[], f32[4]{0}) parameter(0)
  %x = f32[4]{0} get-tuple-element(%t), index=1
  %f = f32[4]{0} fusion(%x), kind=kLoop, calls=%fused
  ROOT %r = (s32[], f32[4]{0}) tuple(%x, %f)
}

ENTRY %main (x: (s32[], f32[4])) -> (s32[], f32[4]) {
  %x = (s32[], f32[4]{0}) parameter(0)
  %h = (s32[], f32[4]{0}) while(%x), condition=%cond, body=%hoisted, backend_config={"known_trip_count":{"n":"7"}}
  ROOT %w = (s32[], f32[4]{0}) while(%h), condition=%cond, body=%step, backend_config={"known_trip_count":{"n":"50"}}
}
"""


def test_kernels_per_step_count_the_step_loops_body():
    """`bioimp.bench.profiling.loop_kernels`: a body's fusions, copies and unfused ops count,
    its parameters, tuples and bitcasts do not, a nested loop's body counts once, and a loop
    XLA hoisted out of the step (another trip count) is listed but not counted."""
    from bioimp.bench import profiling

    out = profiling.loop_kernels(LOOPS_HLO, steps=50)
    assert out["loops"] == [
        {"body": "hoisted", "trips": 7, "kernels": 1, "nested_loops": 0},
        {"body": "step", "trips": 50, "kernels": 4, "nested_loops": 1},
    ]
    assert out["kernels_per_step"] == 4
    assert profiling.loop_kernels(LOOPS_HLO)["kernels_per_step"] == 5


def test_each_backend_has_its_own_plant_and_program_cache(arm):
    """The prepared plants, compiled runs and kept programs of one model are cached under the
    backend's name: a chain program is never served for MJX, nor the other way."""
    chain = sim._plant_and_cache(arm, "off", "chain")
    mjx = sim._plant_and_cache(arm, "off", "mjx")
    assert chain[3][0] == "chain" and mjx[3][0] == "mjx" and chain[3][1:] == mjx[3][1:]
    assert type(chain[0]).__module__ == "bioimp.sim.chain_backend"
    assert type(mjx[0]).__module__ == "bioimp.sim.mjx_backend"
    assert chain[1] is not mjx[1] and chain[2] is not mjx[2]
    assert sim._plant_and_cache(arm, "off", "chain") is chain


def test_a_chain_run_never_imports_mjx():
    """MJX is imported where a run first asks for it (its import takes seconds on a GPU host):
    a fit's and a sweep's modules and a chain simulation in a fresh interpreter leave it out,
    and ``bioimp.sim.mjx_backend`` still resolves afterwards."""
    code = (
        "import sys, bioimp, bioimp.cli, bioimp.fit.run, bioimp.sweep.execute\n"
        "from bioimp import adaptation, sim, tasks\n"
        "t = tasks.get('pouring')\n"
        "sim.simulate(t.model(), t.reference(), adaptation.make(7, **t.gains), n_steps=3,"
        " backend='chain')\n"
        "print('mujoco.mjx' in sys.modules)\n"
        "print(sim.mjx_backend.static_indexing('gathers'), 'mujoco.mjx' in sys.modules)\n"
    )
    out = fresh_python(code).split("\n")
    assert out[:2] == ["False", "gathers True"]


def test_the_suite_times_the_jax_backends_named_and_refuses_none(capsys):
    """`bioimp bench --suite --backends` names the JAX backends the suite's parts time; a list
    without one is refused before anything runs."""
    from bioimp import cli

    assert cli.main(["bench", "--suite", "--backends", "mujoco,naive"]) == 2
    assert "--backends: with --suite, name the JAX backends" in capsys.readouterr().err
