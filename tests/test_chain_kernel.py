"""The chain backend's Pallas kernels (`bioimp.sim._chain_kernel`) held to its XLA loop: every
metric in float64 on the built-in arm (a plant and a force mix per configuration) and on a
user's MJCF (both laws, the three compensations), float32 within its rounding, the gradient
of the reverse-mode rule in float64 (gains, plants, mixes, reference, wrench; truncated too),
the tangent of the forward-mode rule (``kernel="pallas-jvp"``), vmapped over tangents too,
what ``kernel="pallas"`` refuses by name, what ``"auto"`` and a fit pick,
and the kernels' lowering for CUDA. On a CPU the kernel runs in Pallas's interpreter: short runs keep it quick."""

import dataclasses

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest

import bioimp
from bioimp import adaptation, demos, dmp, sim
from bioimp.bench import fitting, throughput
from bioimp.errors import BioimpError
from bioimp.fit import problem as fit_problem_mod
from bioimp.sim import _chain_kernel

# the same float64 arithmetic term for term in another program (the kernel writes the joints'
# sums out where the loop reduces arrays): a few dozen steps agree to rounding, ~1e-15 measured
PARITY_RTOL_F64 = 1e-12
# float32 (eps 1.2e-7): two programs round differently; over 100 steps of a stable closed loop
# the metrics stay within a few hundred eps of each other
PARITY_RTOL_F32 = 3e-5

ARM = """
<mujoco>
  <option timestep="0.0005" integrator="Euler"><flag contact="disable"/></option>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.5" armature="0.01"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1.2"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.5" range="-2 2"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.8"/>
        <site name="ee" pos="0.25 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-60 60"/>
    <motor joint="elbow" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
"""
METRICS = (
    "rmse",
    "max_error",
    "effort",
    "feedback_effort",
    "feedforward_effort",
    "mean_stiffness",
    "final_stiffness",
    "saturation",
    "diverged",
)


@pytest.fixture(scope="module")
def arm(tmp_path_factory):
    path = tmp_path_factory.mktemp("arm") / "arm.xml"
    path.write_text(ARM)
    return bioimp.robots.load(path)


def _gains(n, batch, dtype, seed=0):
    rng = np.random.default_rng(seed)
    return adaptation.make(
        n,
        pi=rng.uniform(0.8, 1.5, batch),
        delta=0.01,
        alpha=rng.uniform(2, 8, (batch, n)),
        beta=rng.uniform(0.5, 5, (batch, n)),
        a=0.2,
        b=10.0,
        k_min=5.0,
        k_max=rng.uniform(100.0, 300.0, (batch, n)),
        batch_shape=(batch,),
        dtype=dtype,
    )


def _reference(start, end, dtype):
    demo = demos.minimum_jerk(start, end, 0.1, 0.0005)
    ref = dmp.fit(demo, 0.0005)
    return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), ref)


def _both(model, ref, g, **kwargs):
    """(kernel, XLA loop) metrics of one call."""
    run = lambda kernel: sim.simulate(
        model, ref, g, backend="chain", kernel=kernel, **kwargs
    )
    return run("pallas").metrics, run("xla").metrics


def _assert_close(got, want, rtol):
    names = [m for m in METRICS if m in want]
    assert names and set(got) == set(want)
    for name in names:
        g, w = np.asarray(got[name], float), np.asarray(want[name], float)
        np.testing.assert_allclose(
            g, w, rtol=rtol, atol=rtol * np.abs(w).max(), err_msg=name
        )


def test_the_kernel_equals_the_xla_loop_on_baxter_with_plants_and_a_force_mix(baxter):
    """5 configurations (a block padded with copies), each with its own plant and mix of two
    wrench profiles at the end effector: every metric as the XLA loop's, float64."""
    batch, steps = 5, 30
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        ref = _reference(np.zeros(7), np.full(7, 0.3), jnp.float64)
        g = _gains(7, batch, jnp.float64)
        plant = throughput.random_plants(baxter, batch, seed=3)
        force = np.zeros((2, steps, 6))
        force[0, :, 2] = -9.81
        force[1, :, 0] = 4.0 * np.sin(np.linspace(0.0, 3.0, steps))
        weights = rng.uniform(0.0, 1.0, (batch, 2))
        got, want = _both(
            baxter,
            ref,
            g,
            n_steps=steps,
            plant=plant,
            force=force,
            force_weights=weights,
        )
    assert got["rmse"].dtype == jnp.float64 and got["rmse"].shape == (batch,)
    assert (
        np.unique(np.asarray(want["rmse"])).size == batch
    )  # the configurations differ
    _assert_close(got, want, PARITY_RTOL_F64)


@pytest.mark.parametrize(
    "law, compensation",
    [("biomimetic", "bias"), ("original", "gravity"), ("biomimetic", "none")],
)
def test_the_kernel_equals_the_xla_loop_on_a_users_mjcf(arm, law, compensation):
    """A two-joint MJCF with a torque limit the law reaches and a joint range, a shared force
    and a (2, 3) batch: both laws and the three compensations, float64."""
    steps = 60
    force = np.zeros((steps, 3))
    force[:, 2] = 5.0
    with jax.enable_x64(True):
        ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float64)
        g = _gains(2, 6, jnp.float64, seed=1)
        g = jax.tree_util.tree_map(lambda a: a.reshape((2, 3) + a.shape[1:]), g)
        got, want = _both(
            arm, ref, g, n_steps=steps, force=force, law=law, compensation=compensation
        )
    assert got["rmse"].shape == (2, 3)
    if compensation == "bias":
        assert np.asarray(want["saturation"]).max() > 0  # the limit is reached
    _assert_close(got, want, PARITY_RTOL_F64)


def test_the_kernel_in_float32_and_with_a_sampled_reference(arm):
    """float32 gains (JAX's default) and a reference given as sampled (x_r, x_r_dot): the
    metrics stay float32 and within float32 rounding of the XLA loop's."""
    steps = 100
    ref = dmp.rollout(_reference([0.0, 0.3], [0.4, -0.2], jnp.float32), steps, 0.0005)
    g = _gains(2, 4, jnp.float32, seed=2)
    got, want = _both(arm, ref, g, n_steps=steps)
    assert got["rmse"].dtype == jnp.float32
    _assert_close(got, want, PARITY_RTOL_F32)


def test_what_the_kernel_refuses_is_named(arm, baxter):
    ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float32)
    g = _gains(2, 2, jnp.float32)
    run = lambda **kw: sim.simulate(arm, ref, g, n_steps=20, **kw)
    with pytest.raises(BioimpError, match=r'kernel: "pallas" .*traces \(trace_every\)'):
        run(backend="chain", kernel="pallas", trace_every=5)
    with pytest.raises(BioimpError, match='kernel: "pallas" .* not backend "mjx"'):
        run(backend="mjx", kernel="pallas")
    with pytest.raises(
        BioimpError, match="kernel: 'cuda' is not one of auto, xla, pallas"
    ):
        run(backend="chain", kernel="cuda")
    with pytest.raises(BioimpError, match="a goal or tau per configuration"):
        run(backend="chain", kernel="pallas", goal=np.tile(ref.goal, (2, 1)))

    # forward mode through the kernel is refused by name
    def loss_of_beta(beta):
        h = dataclasses.replace(g, beta=beta)
        m = sim.simulate(
            arm, ref, h, n_steps=20, backend="chain", kernel="pallas"
        ).metrics
        return m["rmse"].sum()

    tangent = (jnp.ones_like(g.beta),)
    with pytest.raises(BioimpError, match='kernel: "pallas" differentiates in reverse'):
        jax.jvp(loss_of_beta, (g.beta,), tangent)
    # under an outer jax.jit, JAX transforms the kernel call after simulate has returned
    with pytest.raises(TypeError, match="custom_vjp"):
        jax.jit(lambda b: jax.jvp(loss_of_beta, (b,), tangent))(g.beta)
    # jax.jit over the kernel runs it
    forward = jax.jit(loss_of_beta)(g.beta)
    assert np.isfinite(float(forward))


def test_auto_runs_the_kernel_on_a_gpu_for_untraced_calls_only(arm, monkeypatch):
    """``"auto"``: the XLA loop on a CPU; on a GPU the kernel for an untraced call it runs,
    the XLA loop under a trace (jax.grad cannot be told from jax.jvp) or with traces. A fit's
    gradient on a GPU asks for the kernels itself, with the rule of its mode."""
    ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float32)
    args = (_gains(2, 2, jnp.float32), ref, None, None, None)
    opts = sim.SimOptions(n_steps=20)
    fit_problem = lambda gradient: fitting.fit_problem(20, gradient, "chain")[0]
    assert jax.default_backend() != "gpu" and not sim._runs_kernel(opts, False, args)
    assert fit_problem_mod._kernel(fit_problem("reverse")) == "auto"
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert sim._runs_kernel(opts, False, args)
    assert not sim._runs_kernel(opts, True, args)
    assert not sim._runs_kernel(sim.SimOptions(n_steps=20, trace_every=5), False, args)
    assert not sim._runs_kernel(sim.SimOptions(n_steps=20, kernel="xla"), False, args)
    seen = []
    jax.jit(lambda g: seen.append(sim._runs_kernel(opts, False, (g, *args[1:]))) or 0)(
        args[0]
    )
    assert seen == [False]
    assert fit_problem_mod._kernel(fit_problem("reverse")) == "pallas"
    assert fit_problem_mod._kernel(fit_problem("forward")) == "pallas-jvp"


def _loss(model, ref, g, steps, kernel, **kwargs):
    """A scalar of every differentiable metric (the law's gains, the plant, the mixes all
    reach it)."""
    m = sim.simulate(
        model, ref, g, n_steps=steps, backend="chain", kernel=kernel, **kwargs
    ).metrics
    per = (
        m["rmse"]
        + 0.01 * m["max_abs_error"]
        + 1e-3 * (m["effort"] + m["effort_feedback"] + m["effort_feedforward"])
        + 1e-4 * (m["stiffness_mean"] + m["stiffness_final"]).sum(-1)
    )
    return per.sum()


def _assert_grads_close(got, want, rtol):
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        a, b = np.asarray(a, float), np.asarray(b, float)
        assert np.all(np.isfinite(b))
        np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * np.abs(b).max())


@pytest.mark.parametrize(
    "truncate_every, mix, batch",
    [(None, "per-config", 5), (7, "shared", 5), (None, "per-config", 33)],
)
def test_the_kernels_gradient_equals_the_xla_loops(arm, truncate_every, mix, batch):
    """`jax.grad` through the kernels' reverse-mode rule against the XLA loop's, float64:
    with respect to the gains, the plant and the DMP's goal (the reference's cotangent,
    shared by the batch), whole or truncated, with two wrench profiles mixed per
    configuration or once for the batch. 5 configurations run a program each, 33 a block
    each."""
    steps = 40
    rng = np.random.default_rng(4)
    force = np.zeros((2, steps, 6))
    force[0, :, 2] = 5.0
    force[1, :, 0] = 2.0 * np.sin(np.linspace(0.0, 3.0, steps))
    with jax.enable_x64(True):
        ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float64)
        g = _gains(2, batch, jnp.float64, seed=5)
        plant = throughput.random_plants(arm, batch, seed=4)
        plant = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), plant)
        shape = (batch, 2) if mix == "per-config" else (2,)
        weights = rng.uniform(0.5, 1.5, shape)

        def grads(kernel):
            def f(g, goal, plant):
                return _loss(
                    arm,
                    dataclasses.replace(ref, goal=goal),
                    g,
                    steps,
                    kernel,
                    force=force,
                    force_weights=weights,
                    plant=plant,
                    truncate_every=truncate_every,
                )

            return jax.grad(f, argnums=range(3))(g, ref.goal, plant)

        got, want = grads("pallas"), grads("xla")
    _assert_grads_close(got, want, PARITY_RTOL_F64)


@pytest.mark.parametrize("truncate_every, batch", [(None, 5), (7, 5), (None, 33)])
def test_the_tangent_kernel_equals_the_xla_loops_jvp(arm, truncate_every, batch):
    """`jax.jvp` through ``kernel="pallas-jvp"`` (the tangent kernel) against the XLA loop's,
    float64, along a random direction of the gains and the plant with two wrench profiles
    mixed per configuration, whole or truncated; vmapped over three tangents as a
    forward-mode fit pushes them (the values not batched); a tangent of the reference (the
    DMP's goal) refused by name. 5 configurations run a program each, 33 a block each."""
    steps = 40
    force = np.zeros((2, steps, 6))
    force[0, :, 2] = 5.0
    force[1, :, 0] = 2.0 * np.sin(np.linspace(0.0, 3.0, steps))
    rng = np.random.default_rng(6)
    with jax.enable_x64(True):
        ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float64)
        g = _gains(2, batch, jnp.float64, seed=5)
        plant = throughput.random_plants(arm, batch, seed=4)
        plant = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), plant)
        weights = rng.uniform(0.5, 1.5, (batch, 2))
        direction = lambda tree, scale: jax.tree_util.tree_map(
            lambda a: jnp.asarray(scale * rng.normal(size=np.shape(a))), tree
        )
        t_g, t_plant = direction(g, 1.0), direction(plant, 0.01)

        def loss(kernel):
            return lambda g, plant: _loss(
                arm,
                ref,
                g,
                steps,
                kernel,
                force=force,
                force_weights=weights,
                plant=plant,
                truncate_every=truncate_every,
            )

        got = jax.jvp(loss("pallas-jvp"), (g, plant), (t_g, t_plant))
        want = jax.jvp(loss("xla"), (g, plant), (t_g, t_plant))
        _assert_grads_close(got, want, PARITY_RTOL_F64)
        assert abs(float(want[1])) > 1e-6  # the direction moves the loss

        basis = jnp.stack([t_g.beta, 2.0 * t_g.beta, -t_g.beta])

        def pushed(kernel):
            f = lambda beta: loss(kernel)(dataclasses.replace(g, beta=beta), plant)
            push = lambda t: jax.jvp(f, (g.beta,), (t,))
            return jax.jit(jax.vmap(push, out_axes=(None, 0)))(basis)

        _assert_grads_close(pushed("pallas-jvp"), pushed("xla"), PARITY_RTOL_F64)
        moved_goal = lambda goal: _loss(
            arm, dataclasses.replace(ref, goal=goal), g, steps, "pallas-jvp"
        )
        with pytest.raises(BioimpError, match="not of the reference"):
            jax.jvp(moved_goal, (ref.goal,), (jnp.ones_like(ref.goal),))


def _kernel_equations(jaxpr) -> dict:
    """Each Pallas kernel's name -> the equations of its body, nested loops included."""

    def count(j):
        total = 0
        for eqn in j.eqns:
            total += 1
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                total += count(sub)
        return total

    found = {}
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            kernel = eqn.params["jaxpr"]
            found[kernel.debug_info.func_name] = count(kernel)
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            found.update(_kernel_equations(sub))
    return found


def test_the_tangent_kernel_carries_only_the_rows_with_a_tangent(arm):
    """A tangent of the gains' beta alone (a fit of beta) traces a tangent kernel without the
    other rows' terms: fewer equations than a tangent of every gain, the same values."""
    steps = 6
    with jax.enable_x64(True):
        ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float64)
        g = _gains(2, 3, jnp.float64, seed=5)
        loss = lambda g: _loss(arm, ref, g, steps, "pallas-jvp")
        t_all = jax.tree_util.tree_map(jnp.ones_like, g)
        beta_only = lambda beta: loss(dataclasses.replace(g, beta=beta))
        every = jax.make_jaxpr(lambda t: jax.jvp(loss, (g,), (t,)))(t_all).jaxpr
        beta = jax.make_jaxpr(lambda t: jax.jvp(beta_only, (g.beta,), (t,)))(
            t_all.beta
        ).jaxpr
        n_every = _kernel_equations(every)["bioimp_chain_loop_tangent"]
        n_beta = _kernel_equations(beta)["bioimp_chain_loop_tangent"]
        assert n_beta < n_every
        with_every = jax.jvp(
            loss,
            (g,),
            (
                dataclasses.replace(
                    jax.tree_util.tree_map(jnp.zeros_like, g), beta=t_all.beta
                ),
            ),
        )
        with_beta = jax.jvp(beta_only, (g.beta,), (t_all.beta,))
        _assert_grads_close(with_beta, with_every, 1e-12)


def _cuda_module(fn, args) -> str:
    """``fn`` jitted and exported for CUDA on this host: its MLIR text, Triton calls and all."""
    exported = jax.export.export(
        jax.jit(fn),
        platforms=["cuda"],
        disabled_checks=[
            jax.export.DisabledSafetyCheck.custom_call("__gpu$xla.gpu.triton")
        ],
    )(*args)
    return exported.mlir_module()


def test_the_kernel_lowers_for_cuda(baxter):
    """The kernels with plants and a per-configuration force mix lower to Triton programs for
    CUDA, forward and reverse (checked on any host: a lowering error surfaces here, not first
    on a GPU)."""
    prepared = sim._plant_and_cache(baxter, "off", "chain")[0]
    opts = sim.SimOptions(n_steps=50)
    fn = _chain_kernel.batched(prepared, opts, 1, True, True, interpret=False)
    g = _gains(7, 64, jnp.float32)
    ref = _reference(np.zeros(7), np.full(7, 0.3), jnp.float32)
    plant = sim.plant_params(baxter, (64,), mass_scale=1.1, friction=0.2)
    plant = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), plant)
    force = jnp.zeros((50, 2, 6), jnp.float32)
    weights = jnp.ones((64, 2), jnp.float32)
    # the forward kernel, the one that stores the carry, and the reverse kernel
    loss = lambda *a: fn(*a)[0]["rmse"].sum()
    args = (g, ref, force, weights, plant)
    text = _cuda_module(
        lambda *a: (fn(*a), jax.grad(loss, argnums=(0, 2, 3, 4))(*a)), args
    )
    assert text.count("__gpu$xla.gpu.triton") == 3
    assert "bioimp_chain_loop" in text and "bioimp_chain_loop_reverse" in text
    # a fit's few starts: a program a configuration, its values scalars
    few = lambda a: a[:8]
    few_args = (
        jax.tree_util.tree_map(few, g),
        ref,
        force,
        few(weights),
        jax.tree_util.tree_map(few, plant),
    )
    text = _cuda_module(
        lambda *a: (fn(*a), jax.grad(loss, argnums=(0, 2, 3, 4))(*a)), few_args
    )
    assert text.count("__gpu$xla.gpu.triton") == 3
    # the forward-mode rule: the tangent kernel alone, batched over tangents, gives the values
    fn = _chain_kernel.batched(
        prepared,
        dataclasses.replace(opts, kernel="pallas-jvp"),
        1,
        True,
        True,
        interpret=False,
    )
    pushed = lambda g, *rest: jax.vmap(
        lambda t: jax.jvp(
            lambda a: fn(dataclasses.replace(g, alpha=a), *rest)[0]["rmse"],
            (g.alpha,),
            (t,),
        ),
        out_axes=(None, 0),
    )(jnp.stack([jnp.ones_like(g.alpha), -jnp.ones_like(g.alpha)]))
    text = _cuda_module(pushed, args)
    assert text.count("__gpu$xla.gpu.triton") == 1
    assert "bioimp_chain_loop_tangent" in text
    text = _cuda_module(pushed, few_args)  # a program a configuration
    assert text.count("__gpu$xla.gpu.triton") == 1


@pytest.mark.parametrize("count", [1, 2, 5, 29, 32, 46])
def test_a_joined_store_is_read_back_in_order(count):
    """`_joined` packs (BLOCK, 1) values into one (BLOCK, 2^k) value in a shuffled order that
    `_joined_positions` names; `_columns` splits a value back into its columns."""
    values = [jnp.full((4, 1), float(i)) for i in range(count)]
    joined = _chain_kernel._joined(values)
    assert joined.shape == (4, _chain_kernel._pow2(count))
    columns = _chain_kernel._columns(joined, joined.shape[1])
    at = _chain_kernel._joined_positions(count)
    assert [float(columns[p][0, 0]) for p in at] == list(range(count))
    assert sorted(at) == sorted(set(at))  # each value its own column
    first = _chain_kernel._columns(joined[:, at], count)
    assert [float(c[0, 0]) for c in first] == list(range(count))


def _kernel_primitives(jaxpr, found=None) -> dict:
    """Each Pallas kernel's name -> the set of primitives in its body, nested loops included."""
    found = {} if found is None else found

    def names(j, out):
        for eqn in j.eqns:
            out.add(eqn.primitive.name)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                names(sub, out)
        return out

    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "pallas_call":
            kernel = eqn.params["jaxpr"]
            found[kernel.debug_info.func_name] = names(kernel, set())
        for sub in jax.extend.core.jaxprs_in_params(eqn.params):
            _kernel_primitives(sub, found)
    return found


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_the_float32_kernels_take_their_own_sine_and_cosine(arm, dtype):
    """In float32 the kernels' joint rotations use `sincos_f32` (shorter code, a quicker
    step), no libdevice sin or cos; in float64 JAX's own."""
    with jax.enable_x64(dtype == jnp.float64):
        ref = _reference([0.0, 0.3], [0.4, -0.2], dtype)
        g = _gains(2, 3, dtype, seed=5)
        loss = lambda g: _loss(arm, ref, g, 4, "pallas-jvp")
        t = jax.tree_util.tree_map(jnp.ones_like, g)
        jaxpr = jax.make_jaxpr(lambda t: jax.jvp(loss, (g,), (t,)))(t).jaxpr
    kernels = _kernel_primitives(jaxpr)
    assert set(kernels) == {"bioimp_chain_loop_tangent"}
    trig = {"sin", "cos"} & kernels["bioimp_chain_loop_tangent"]
    assert trig == (set() if dtype == jnp.float32 else {"sin", "cos"})


@pytest.mark.parametrize("fused", [True, False])
def test_the_kernels_float32_sincos_is_within_2_ulp(fused):
    """`sincos_f32` (the kernels' float32 sine and cosine) against float64 numpy on 200,001
    angles in [-50, 50] rad, zeros and quadrant edges included: within 2 ulp of the exact
    values, compiled (where XLA may fuse multiply-adds) or op by op (where it cannot); its
    derivative is (cos, -sin)."""
    x = np.concatenate(
        [
            np.linspace(-50.0, 50.0, 200_001),
            np.pi / 2 * np.arange(-31, 32),
            np.pi / 4 * np.arange(-63, 64, 2),
        ]
    ).astype(np.float32)
    if fused:
        sin, cos = jax.jit(_chain_kernel.sincos_f32)(jnp.asarray(x))
    else:
        with jax.disable_jit():
            sin, cos = _chain_kernel.sincos_f32(jnp.asarray(x))
    exact = x.astype(np.float64)
    for got, want in ((sin, np.sin(exact)), (cos, np.cos(exact))):
        ulp = np.spacing(np.abs(want).astype(np.float32)).astype(np.float64)
        assert np.max(np.abs(np.asarray(got, np.float64) - want) / ulp) <= 2.0
    (s, c), (ds, dc) = jax.jvp(
        _chain_kernel.sincos_f32, (x[:5],), (np.ones(5, np.float32),)
    )
    np.testing.assert_array_equal(ds, c)
    np.testing.assert_array_equal(dc, -s)


def _count_step_traces(monkeypatch) -> list:
    """A list that grows by one each time a kernel's step (`_chain_kernel._Program.step`) is
    traced."""
    calls = []
    step = _chain_kernel._Program.step
    monkeypatch.setattr(
        _chain_kernel._Program,
        "step",
        lambda self, *a: calls.append(1) or step(self, *a),
    )
    return calls


def test_under_jit_tells_an_outer_jit_from_eager_transformations():
    from bioimp.sim import _inputs

    seen = []
    note = lambda x: seen.append(_inputs.under_jit(x)) or x
    jax.jit(note)(1.0)
    jax.jit(lambda x: jax.vmap(lambda y: jax.jvp(note, (y,), (y,))[0])(x))(jnp.ones(2))
    jax.jvp(note, (1.0,), (1.0,))
    jax.vmap(note)(jnp.ones(2))
    assert seen == [True, True, False, False]
    assert not _inputs.under_jit(jnp.ones(2)) and not _inputs.under_jit(None)


def test_the_kernels_trace_into_an_outer_jit_and_stay_cached_eagerly(arm, monkeypatch):
    """Under an outer `jax.jit`, `bioimp.simulate` traces the kernels into that program: the
    tangent kernel alone, its inputs converted as simulate's own jit converts them (a float64
    numpy gain where x64 is off becomes float32). Eager `jax.jvp` goes through simulate's jit,
    which traces the primal too but only once: a second call traces nothing. The values agree
    either way."""
    calls = _count_step_traces(monkeypatch)
    ref = _reference([0.0, 0.3], [0.4, -0.2], jnp.float32)
    g = _gains(2, 3, jnp.float32)
    g = dataclasses.replace(g, delta=np.asarray(g.delta, np.float64))
    t = jnp.ones_like(g.pi)
    loss = lambda pi: _loss(arm, ref, dataclasses.replace(g, pi=pi), 8, "pallas-jvp")
    eager = [jax.jvp(loss, (g.pi,), (t,)) for _ in range(2)]
    # the forward kernel (the primal) and the tangent kernel, once
    assert len(calls) == 2
    jitted = jax.jit(lambda pi: jax.jvp(loss, (pi,), (t,)))(g.pi)
    assert len(calls) == 3  # the tangent kernel alone
    for got, want in zip(jitted, eager[0], strict=True):
        assert got.dtype == jnp.float32
        np.testing.assert_allclose(got, want, rtol=1e-5)


@pytest.mark.parametrize("gradient, traced", [("forward", 1), ("reverse", 2)])
def test_a_fits_step_traces_the_kernels_step_once_a_kernel(
    monkeypatch, gradient, traced
):
    """Tracing the pouring fit's step traces the chain's step once a kernel it runs: the
    tangent kernel (forward mode), or the forward kernel that stores the carries and the
    reverse kernel. Not the tangent kernel a second time for its batching rule, and not the
    forward kernel as the primal of the custom rule (JAX traces that for a rule called under a
    jit of its own, so `bioimp.simulate` traces the kernels into an outer jit's program
    directly, `bioimp.sim._inputs.under_jit`). The trace is much of the step's wait on an
    empty compilation cache (BENCHMARKS.md)."""
    from bioimp.bench import fitting
    from bioimp.fit import problem as fit_problem

    kernel = "pallas-jvp" if gradient == "forward" else "pallas"
    monkeypatch.setattr(fit_problem, "_kernel", lambda problem: kernel)
    calls = _count_step_traces(monkeypatch)
    problem, published = fitting.fit_problem(20, gradient, "chain")
    z = jnp.zeros((4, len(published)), jnp.float32)
    jaxpr = jax.make_jaxpr(fit_problem._setup(problem))(z).jaxpr
    assert len(calls) == traced
    names = set(_kernel_primitives(jaxpr))
    assert names == (
        {"bioimp_chain_loop_tangent"}
        if gradient == "forward"
        else {"bioimp_chain_loop", "bioimp_chain_loop_reverse"}
    )
