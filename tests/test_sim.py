"""The closed loop on both backends: MJX against the MuJoCo C oracle, the law in a divergent field,
the paper's gain sets, compilation, transforms, gradients and bad input."""

import dataclasses
import sys

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bioimp
from bioimp import adaptation, demos, dmp
from bioimp.errors import BioimpError
from bioimp.sim import _remat, mjx_backend

from .conftest import DT, NEUTRAL, REACH, SMALL_ARM_TASK

ONE_SECOND = 2000  # control steps at 2000 Hz
JAX_BACKENDS = ("mjx", "chain")  # held to the C backend by the same tests
# A torque that chatters at its limit: the share of steps at the limit agrees across backends
# to this (20 of 400 steps; float32 and float64 MJX each differ from C by 7-9 net steps there)
SATURATION_ATOL = 0.05
# MJX runs float32, the C backend float64; over 1 s the metrics agree to better than this.
PARITY_RTOL_F32 = 1e-3
PARITY_RTOL_F64 = 1e-6


@pytest.fixture(scope="module")
def reach_dmp():
    demo = demos.reach_with_detour(NEUTRAL, NEUTRAL + REACH, 1.5, DT, amplitude=0.2)
    return dmp.fit(demo, DT)


def _random_gains(n, seed=0, dtype=None, joints=7):
    """The pouring gains (Sec. 4.1) first (their first ``joints`` joints), then random ones
    around the paper's ranges."""
    rng = np.random.default_rng(seed)
    pour = adaptation.PAPER_GAINS["pouring"]
    b = n - 1
    return adaptation.make(
        joints,
        pi=np.r_[pour["pi"], rng.uniform(0.8, 1.5, b)],
        delta=np.r_[pour["delta"], rng.uniform(0.005, 0.012, b)],
        alpha=np.r_[[pour["alpha"][:joints]], rng.uniform(2, 8, (b, joints))],
        beta=np.r_[[pour["beta"][:joints]], rng.uniform(0.2, 5, (b, joints))],
        a=np.r_[pour["a"], rng.uniform(0.05, 0.8, b)],
        b=np.r_[pour["b"], rng.uniform(8, 12, b)],
        k_min=np.r_[pour["k_min"], rng.uniform(2, 15, b)][:, None],
        k_max=200.0,
        dtype=dtype,
    )


def _assert_metrics_close(a, b, rtol):
    assert a.keys() == b.keys()
    for name in a:
        x, y = np.asarray(a[name], float), np.asarray(b[name], float)
        np.testing.assert_allclose(
            x, y, rtol=rtol, atol=rtol * np.abs(y).max(), err_msg=name
        )


def _saw_force(n_steps, amplitude=20.0, hz=0.5):
    t = DT * np.arange(n_steps)
    f = np.zeros((n_steps, 3))
    f[:, 0] = amplitude * np.sin(2 * np.pi * hz * t)  # push-pull along the world x axis
    return f


# chain's float32 parity at this tolerance runs by default in tests/test_plant.py (random
# plants) and its float64 parity in tests/test_chain_backend.py; with traces here, under -m slow
@pytest.mark.parametrize(
    "backend", ["mjx", pytest.param("chain", marks=pytest.mark.slow)]
)
def test_parity_mjx_vs_c(baxter, reach_dmp, backend):
    gains = _random_gains(6)
    kwargs = dict(n_steps=ONE_SECOND, force=_saw_force(ONE_SECOND), trace_every=100)
    c = bioimp.simulate(baxter, reach_dmp, gains, backend="mujoco", **kwargs)
    x = bioimp.simulate(baxter, reach_dmp, gains, backend=backend, **kwargs)
    assert (c.backend, x.backend) == ("mujoco", backend)
    assert not np.any(np.asarray(c.metrics["diverged"]))
    _assert_metrics_close(x.metrics, c.metrics, PARITY_RTOL_F32)
    for name in bioimp.sim.TRACE_FIELDS:
        assert x.traces[name].shape == (6, ONE_SECOND // 100, 7)
        np.testing.assert_allclose(
            np.asarray(x.traces[name]),
            c.traces[name],
            rtol=PARITY_RTOL_F32,
            atol=PARITY_RTOL_F32 * np.abs(c.traces[name]).max(),
            err_msg=name,
        )


@pytest.mark.parametrize("backend", JAX_BACKENDS)
def test_per_configuration_conditions_parity_and_single_runs(
    baxter, reach_dmp, backend
):
    """Goals, taus and force-profile mixes that differ per configuration: each JAX backend
    agrees with C, and each batched row equals its configuration simulated alone."""
    n = 3
    gains = _random_gains(n, seed=5)
    goal = np.asarray(reach_dmp.goal) + np.array([[0.0], [0.05], [-0.05]])
    tau = np.array([1.0, 1.2, 0.9])
    profiles = np.stack([_saw_force(1000), _saw_force(1000, amplitude=5.0, hz=2.0)])
    weights = np.array([[1.0, 0.0], [0.5, 2.0], [0.0, 1.0]])
    kwargs = dict(
        n_steps=1000, goal=goal, tau=tau, force=profiles, force_weights=weights
    )
    c = bioimp.simulate(baxter, reach_dmp, gains, backend="mujoco", **kwargs)
    x = bioimp.simulate(baxter, reach_dmp, gains, backend=backend, **kwargs)
    _assert_metrics_close(x.metrics, c.metrics, PARITY_RTOL_F32)
    for b in range(n):
        one = bioimp.simulate(
            baxter,
            reach_dmp,
            jax.tree_util.tree_map(lambda a, b=b: a[b], gains),
            backend="mujoco",
            n_steps=1000,
            goal=goal[b],
            tau=tau[b],
            force=np.tensordot(weights[b], profiles, axes=1),
        )
        # float64 throughout on the C backend (its DMP reference is rolled out in float64 too)
        for name in ("rmse", "effort", "stiffness_final"):
            np.testing.assert_allclose(
                np.asarray(one.metrics[name]), np.asarray(c.metrics[name])[b], rtol=1e-9
            )
    assert len({float(v) for v in np.asarray(c.metrics["rmse"])}) == n


def test_parity_gravity_compensation_and_original_law(baxter, reach_dmp):
    gains = _random_gains(3, seed=2)
    kwargs = dict(
        n_steps=1000, compensation="gravity", law="original", joint_limits="on"
    )
    c = bioimp.simulate(baxter, reach_dmp, gains, backend="mujoco", **kwargs)
    x = bioimp.simulate(baxter, reach_dmp, gains, backend="mjx", **kwargs)
    _assert_metrics_close(x.metrics, c.metrics, PARITY_RTOL_F32)


# chain's float64 parity over the paper's tasks runs by default (tests/test_chain_backend.py)
@pytest.mark.parametrize(
    "backend", ["mjx", pytest.param("chain", marks=pytest.mark.slow)]
)
def test_parity_float64(baxter, reach_dmp, backend):
    # put on the device in float32 first: the float64 run gets its own plant
    model = baxter
    bioimp.simulate(model, reach_dmp, _random_gains(1), backend=backend, n_steps=2)
    with jax.enable_x64(True):
        params = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float64), reach_dmp
        )
        gains = _random_gains(3, seed=3, dtype=jnp.float64)
        kwargs = dict(n_steps=ONE_SECOND, trace_every=100)
        c = bioimp.simulate(model, params, gains, backend="mujoco", **kwargs)
        x = bioimp.simulate(model, params, gains, backend=backend, **kwargs)
        assert x.metrics["rmse"].dtype == jnp.float64
    _assert_metrics_close(x.metrics, c.metrics, PARITY_RTOL_F64)
    for (
        name
    ) in bioimp.sim.TRACE_FIELDS:  # the compliant profile too, not only its scores
        np.testing.assert_allclose(
            np.asarray(x.traces[name]),
            c.traces[name],
            rtol=PARITY_RTOL_F64,
            atol=PARITY_RTOL_F64 * np.abs(c.traces[name]).max(),
            err_msg=name,
        )


DIVERGENT_ARM = """
<mujoco>
  <option timestep="0.0005" gravity="0 0 0"/>
  <worldbody>
    <body>
      <joint name="q" type="hinge" axis="0 0 1" stiffness="-{kappa}" springref="0" armature="0.05"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
    </body>
  </worldbody>
  <actuator><motor joint="q" ctrlrange="-100 100"/></actuator>
</mujoco>
"""


@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
def test_divergent_field_is_stabilised(tmp_path, backend):
    """1-DOF arm in a divergent field tau_ext = kappa (q - 0) (a negative joint spring): the law
    raises K above kappa and holds the reference, as in the paper's motivation ([26, 28])."""
    kappa = 20.0
    path = tmp_path / "divergent.xml"
    path.write_text(DIVERGENT_ARM.format(kappa=kappa))
    model = bioimp.robots.load(path)
    n = 6000
    move = demos.minimum_jerk([0.0], [0.1], 0.5, DT)
    reference = np.concatenate([move, np.full((n - len(move), 1), 0.1)])
    gains = adaptation.make(
        1,
        pi=1.0,
        delta=0.01,
        alpha=5.0,
        beta=30.0,
        a=0.05,
        b=10.0,
        k_min=2.0,
        k_max=200.0,
    )
    r = bioimp.simulate(model, reference, gains, backend=backend, trace_every=100)
    k = np.asarray(r.traces["k"])[:, 0]
    q = np.asarray(r.traces["q"])[:, 0]
    assert not bool(r.metrics["diverged"])
    assert k[-1] > kappa  # stiffer than the field
    assert k[0] < kappa  # ... which it was not at the start
    # held: the residual error is the field's torque over K (kappa q / K = 0.011 rad at K_max)
    assert abs(q[-1] - 0.1) < 0.02
    assert abs(q[-1] - q[-10]) < 1e-3  # settled, not drifting away


def test_paper_gain_sets_are_stable(baxter):
    """Sec. 4's three published gain sets on the Baxter model, 3 s each, none diverges."""
    demo = demos.reach_with_detour(NEUTRAL, NEUTRAL + REACH, 3.0, DT, amplitude=0.2)
    params = dmp.fit(demo, DT)
    n = len(demo)
    for name in ("pouring", "handover"):
        r = bioimp.simulate(
            baxter, params, adaptation.paper(name), n_steps=n, backend="mujoco"
        )
        assert not bool(r.metrics["diverged"]), name
        assert float(r.metrics["rmse"]) < 0.2, name
    r = bioimp.simulate(
        baxter,
        NEUTRAL,
        adaptation.paper("sawing"),
        n_steps=n,
        force=_saw_force(n),
        backend="mujoco",
    )
    assert not bool(r.metrics["diverged"])


def test_divergence_is_flagged_with_nan_metrics(tmp_path):
    path = tmp_path / "divergent.xml"
    path.write_text(DIVERGENT_ARM.format(kappa=400.0))  # beyond K_max: cannot be held
    model = bioimp.robots.load(path)
    reference = np.concatenate(
        [demos.minimum_jerk([0.0], [0.1], 0.5, DT), np.full((3000, 1), 0.1)]
    )
    gains = adaptation.make(
        1,
        pi=1.0,
        delta=0.01,
        alpha=0.0,
        beta=1.0,
        a=0.05,
        b=10.0,
        k_min=2.0,
        k_max=50.0,
    )
    for backend in ("mujoco", "mjx"):
        r = bioimp.simulate(model, reference, gains, backend=backend)
        assert bool(r.metrics["diverged"]), backend
        assert np.isnan(float(r.metrics["rmse"])), backend


def test_one_compilation_per_shape(small_arm, monkeypatch):
    reference = small_arm[1]
    model = bioimp.tasks.get(SMALL_ARM_TASK).model()  # fresh: nothing compiled yet
    monkeypatch.setattr(
        mjx_backend, "rollout", chex.assert_max_traces(mjx_backend.rollout, n=1)
    )
    for seed in range(3):  # new values, same shapes: no retrace
        gains = _random_gains(4, seed=seed, joints=3)
        bioimp.simulate(model, reference, gains, n_steps=100, backend="mjx")


def test_jit_eager_vmap_and_loop_agree(small_arm):
    """A batch, each configuration alone, and the unjitted loop give the same metrics (on the
    small arm: the property is the loop's)."""
    model, reference, _ = small_arm
    gains = _random_gains(3, seed=5, joints=3)
    n = 200
    batched = bioimp.simulate(model, reference, gains, n_steps=n, backend="mjx").metrics
    plant = mjx_backend.Plant(model)
    opts = bioimp.sim.SimOptions(n_steps=n)
    for i in range(3):
        one = jax.tree_util.tree_map(lambda a, i=i: a[i], gains)
        looped = bioimp.simulate(
            model, reference, one, n_steps=n, backend="mjx"
        ).metrics
        for name in batched:
            np.testing.assert_allclose(
                np.asarray(batched[name][i], float),
                np.asarray(looped[name], float),
                rtol=1e-5,
                err_msg=name,
            )
        if i:  # unjitted, once: each eager call traces and compiles its scan anew
            continue
        eager, _ = mjx_backend.rollout(plant, opts, one, reference)
        for name in batched:
            np.testing.assert_allclose(
                np.asarray(eager[name], float),
                np.asarray(looped[name], float),
                rtol=1e-5,
                err_msg=name,
            )


@pytest.mark.slow  # every field, along random directions, runs in CI below
@pytest.mark.parametrize("backend", JAX_BACKENDS)
def test_gradient_matches_finite_differences(baxter, reach_dmp, backend):
    """jax.grad through bioimp.simulate (each JAX backend), against central differences, in
    float64."""
    with jax.enable_x64(True):
        model = bioimp.robots.load("baxter_left")
        params = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float64), reach_dmp
        )
        base = adaptation.paper("pouring", dtype=jnp.float64)  # K leaves K_min here

        def loss(beta_scale):
            g = dataclasses.replace(base, beta=base.beta * beta_scale)
            m = bioimp.simulate(model, params, g, n_steps=1000, backend=backend).metrics
            return m["rmse"] + 1e-3 * m["effort"]

        grad = jax.grad(loss)(1.0)
        h = 1e-4
        fd = (loss(1.0 + h) - loss(1.0 - h)) / (2 * h)
    assert np.isfinite(float(grad)) and float(grad) != 0.0
    np.testing.assert_allclose(float(grad), float(fd), rtol=1e-4)


def test_default_backend_follows_the_device(baxter):
    """The C engine where JAX sees only CPUs; on an accelerator the chain backend for the arm
    (a serial chain)."""
    want = "mujoco" if jax.default_backend() == "cpu" else "chain"
    assert bioimp.sim.default_backend(baxter) == want
    r = bioimp.simulate(baxter, NEUTRAL, adaptation.paper("sawing"), n_steps=10)
    assert r.backend == want
    assert r.device == (
        "cpu:mujoco-c" if want == "mujoco" else bioimp.sim.device_name()
    )


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"reference": np.zeros((100, 6))},
            "reference: has 6 joints but the model has 7",
        ),
        ({"reference": np.full((100, 7), np.nan)}, "reference: contains NaN"),
        ({"force": np.zeros((100, 2))}, "force: must be"),
        ({"force": np.zeros((10, 3))}, "force: has 10 samples"),
        ({"trace_every": 7}, "trace_every: must be a positive divisor"),
        ({"backend": "warp"}, "backend"),
        ({"goal": np.zeros(7)}, "goal, tau: apply to a DMP reference only"),
        ({"force_weights": np.ones(1)}, "force_weights: given without a force"),
        (
            {"force": np.zeros((2, 100, 3)), "force_weights": np.ones(3)},
            r"force_weights: expected \(2,\)",
        ),
        ({"compensation": "full"}, "compensation"),
        ({"n_steps": 500}, "n_steps: 500 is longer than the reference"),
        ({"gains": "pouring"}, "gains: must be a bioimp.adaptation.Gains"),
        ({"reference": "pouring"}, "reference: a posture .* got str 'pouring'"),
        (
            {
                "gains": dataclasses.replace(
                    adaptation.paper("pouring"), beta=np.ones((3, 7))
                )
            },
            r"gains.beta: has shape \(3, 7\), but the gains' batch shape .* makes it \(7,\)",
        ),
        ({"nthread": -1}, r"nthread: must be an integer >= 0 \(0: all CPUs\), got -1"),
        ({"nthread": "a"}, "nthread: must be an integer >= 0"),
        (
            {
                "gains": adaptation.make(
                    6, **{**adaptation.PAPER_GAINS["sawing"], "beta": 1.0}
                )
            },
            "gains: built for 6 joints",
        ),
    ],
)
def test_bad_input(baxter, kwargs, message):
    args = dict(reference=np.tile(NEUTRAL, (100, 1)), gains=adaptation.paper("pouring"))
    args.update(kwargs)
    reference, gains = args.pop("reference"), args.pop("gains")
    with pytest.raises(BioimpError, match=message):
        bioimp.simulate(baxter, reference, gains, **args)


def test_wrong_gain_shape_is_named():
    with pytest.raises(BioimpError, match="gains.beta: expected a scalar or 7 values"):
        adaptation.paper("pouring", beta=[0.3] * 6)
    with pytest.raises(BioimpError, match="gains.k_min: must be >= 0"):
        adaptation.paper("pouring", k_min=-1.0)


def test_dmp_reference_with_wrong_joints(baxter):
    params = dmp.fit(np.zeros((10, 3)), DT)
    with pytest.raises(BioimpError, match="the DMP has 3 joints but the model has 7"):
        bioimp.simulate(baxter, params, adaptation.paper("pouring"), n_steps=10)


def test_an_integrator_a_backend_would_not_run_is_refused(tmp_path):
    """MJX runs Euler; the C backend's split step (mj_step1, mj_step2) runs Euler and the implicit
    integrators but would run RK4 as Euler, so RK4 is refused there rather than misreported."""
    gains = adaptation.make(
        1, pi=1.0, delta=0.01, alpha=1.0, beta=1.0, a=0.1, b=1.0, k_min=1, k_max=10
    )

    def arm(integrator):
        path = tmp_path / f"{integrator}.xml"
        path.write_text(
            DIVERGENT_ARM.format(kappa=1.0).replace(
                'gravity="0 0 0"', f'gravity="0 0 0" integrator="{integrator}"'
            )
        )
        return bioimp.robots.load(path)

    for backend in ("mjx", "mujoco"):
        with pytest.raises(BioimpError, match="model.opt.integrator"):
            bioimp.simulate(arm("RK4"), np.zeros(1), gains, n_steps=10, backend=backend)
    with pytest.raises(BioimpError, match="model.opt.integrator: the MJX backend"):
        bioimp.simulate(arm("implicit"), np.zeros(1), gains, n_steps=10, backend="mjx")
    r = bioimp.simulate(
        arm("implicit"), np.zeros(1), gains, n_steps=10, backend="mujoco"
    )
    assert r.backend == "mujoco"


def test_a_model_edited_in_place_is_simulated_as_edited_on_mjx(tmp_path):
    """MJX puts a model on the device once and caches it; an edit to the same model object (the
    joint's spring here) is seen by the next run, which agrees with the C backend's again."""
    path = tmp_path / "arm.xml"
    path.write_text(DIVERGENT_ARM.format(kappa=20.0))
    model = bioimp.robots.load(path)
    reference = demos.minimum_jerk([0.0], [0.1], 0.1, DT)
    gains = adaptation.make(
        1, pi=1.0, delta=0.01, alpha=5.0, beta=30.0, a=0.05, b=10.0, k_min=2, k_max=200
    )

    def both():
        return [
            float(bioimp.simulate(model, reference, gains, backend=b).metrics["rmse"])
            for b in ("mjx", "mujoco")
        ]

    before = both()
    model.jnt_stiffness[0] = -100.0  # a stronger divergent field
    after = both()
    np.testing.assert_allclose(after[0], after[1], rtol=PARITY_RTOL_F32)
    assert abs(after[1] - before[1]) > 10 * PARITY_RTOL_F32 * before[1]


def test_first_use_inside_jit_does_not_leak_tracers(small_arm):
    """The MJX plant is built and cached on a model's first use; when that first use is inside
    jax.jit, the cached arrays must still be concrete, or every later call fails (the small
    arm's)."""
    reference = small_arm[1]
    model = bioimp.tasks.get(SMALL_ARM_TASK).model()  # a model never simulated before
    gains = _random_gains(2, joints=3)
    run = lambda g: (
        bioimp.simulate(model, reference, g, n_steps=20, backend="mjx").metrics
    )
    first = jax.jit(run)(gains)
    again = jax.jit(lambda g: run(g))(gains)
    eager = run(gains)
    # two traces, two compiles: equal to float32 rounding, not necessarily bitwise
    np.testing.assert_allclose(
        np.asarray(first["rmse"]),
        np.asarray(again["rmse"]),
        rtol=8 * np.finfo(np.float32).eps,
    )
    np.testing.assert_allclose(
        np.asarray(first["rmse"]), np.asarray(eager["rmse"]), rtol=1e-6
    )


@pytest.mark.parametrize(
    "every, n_steps, unroll",
    [
        (1, 7, 1),
        ((1,), 7, 3),
        ((1, 5), 7, 1),  # levels inside a block of 1 are moot
        ((5, 1), 23, 1),  # blocks of 5, each step alone inside, a tail of 3
        ((3, 2, 1), 20, 1),
        (10, 23, 2),
        ((10, 3), 23, 1),
        ((20, 1), 10, 1),  # a block longer than the run is dropped
        (1, 1, 1),
    ],
)
@pytest.mark.parametrize("with_xs", [False, True])
def test_checkpointed_scan_equals_a_plain_scan(every, n_steps, unroll, with_xs):
    """Every block layout gives the plain scan's carry and gradient (a toy body, in seconds)."""
    xs = {"x": jnp.linspace(0.0, 1.0, n_steps)} if with_xs else {}

    def body(c, x):
        drive = x["x"] if x else 0.5
        return jnp.sin(c) * c[::-1] + drive

    def final(c0, every, unroll=1):
        out = _remat.checkpointed_scan(body, c0, xs, n_steps, every, unroll)
        return jnp.sum(out**2)

    c0 = jnp.array([0.3, -0.2, 0.9])
    want = jax.value_and_grad(lambda c: final(c, None))(c0)
    got = jax.value_and_grad(lambda c: final(c, every, unroll))(c0)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-6)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-5)


@pytest.mark.slow  # ~6 min of gradient compiles on 2 cores; in CI the toy-body test above
# checks every layout and the memory test below the default's long horizon
def test_checkpointed_blocks_change_neither_values_nor_gradients(baxter, reach_dmp):
    """The rematerialised scan only trades memory for recomputation."""
    gains = _random_gains(2, seed=7)

    def loss(g, every):
        m = bioimp.simulate(
            baxter, reach_dmp, g, n_steps=65, backend="mjx", checkpoint_every=every
        ).metrics
        return jnp.mean(m["rmse"]) + 1e-3 * jnp.mean(m["effort"])

    plain = jax.value_and_grad(lambda g: loss(g, None))(gains)
    # nested blocks; each step alone; each step alone inside blocks
    for every in ((20, 6), 1, (20, 1)):
        blocked = jax.value_and_grad(lambda g, every=every: loss(g, every))(gains)
        np.testing.assert_allclose(float(plain[0]), float(blocked[0]), rtol=1e-6)
        for a, b in zip(
            jax.tree_util.tree_leaves(plain[1]),
            jax.tree_util.tree_leaves(blocked[1]),
            strict=True,
        ):
            np.testing.assert_allclose(
                np.asarray(a), np.asarray(b), rtol=2e-4, atol=1e-9, err_msg=str(every)
            )
    with pytest.raises(BioimpError, match="checkpoint_every"):
        bioimp.simulate(baxter, reach_dmp, gains, n_steps=10, checkpoint_every=(10, 0))


@pytest.mark.parametrize("n", [1, 2, 7, 16])
def test_unrolled_spd_solve_matches_cho_solve_values_and_gradients(n):
    """`_linalg.solve_spd` (Euler's damping solve) is Cholesky, written out: same x, same VJP."""
    from bioimp.sim import _linalg

    rng = np.random.default_rng(n)
    r = rng.normal(size=(n, n))
    a = jnp.asarray(r @ r.T + n * np.eye(n))
    b = jnp.asarray(rng.normal(size=n))

    def library(a, b):
        return jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(a, lower=True), b)

    x = _linalg.solve_spd(
        a, b
    )  # float32 (the tests run without x64), a well-conditioned a
    np.testing.assert_allclose(np.asarray(a @ x), np.asarray(b), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(
        np.asarray(x), np.asarray(library(a, b)), rtol=1e-5, atol=1e-6
    )
    w = jnp.asarray(rng.normal(size=n))
    ga = jax.grad(lambda a, b: w @ _linalg.solve_spd(a, b), argnums=(0, 1))(a, b)
    gl = jax.grad(lambda a, b: w @ library(a, b), argnums=(0, 1))(a, b)
    # only the lower triangle is read, so compare the gradients on symmetric perturbations
    sym = lambda g: np.asarray(g + g.T - jnp.diag(jnp.diag(g)))
    np.testing.assert_allclose(
        np.tril(sym(ga[0])), np.tril(sym(gl[0])), rtol=1e-5, atol=1e-8
    )
    np.testing.assert_allclose(
        np.asarray(ga[1]), np.asarray(gl[1]), rtol=1e-5, atol=1e-8
    )
    assert np.isnan(np.asarray(_linalg.solve_spd(-a, b))).all()


def test_unrolled_damping_solve_equals_mjx_euler(baxter, reach_dmp):
    """The Baxter arm's implicit-damping step through the unrolled solve, against `mjx.euler`'s own."""
    gains = jax.tree_util.tree_map(lambda a: a[0], _random_gains(1, seed=3))
    plant = mjx_backend.Plant(baxter)
    assert (
        plant.mx_advance is not None
    )  # the arm has joint damping: the unrolled path applies
    out = []
    for solve in ("unrolled", "mjx"):
        opts = bioimp.sim.SimOptions(n_steps=400, damping_solve=solve)
        out.append(mjx_backend.rollout(plant, opts, gains, reach_dmp)[0])
    _assert_metrics_close(*out, rtol=1e-5)
    with pytest.raises(
        BioimpError, match="damping_solve: 'lu' is not one of unrolled, mjx"
    ):
        bioimp.sim.SimOptions(n_steps=1, damping_solve="lu")


def test_every_matrix_product_runs_at_full_float32(small_arm):
    """No TF32 on a GPU: each dot in the forward loop and in its gradient is traced HIGHEST
    (the small arm's loop: the same MJX passes and controller as the Baxter arm's)."""
    model, reference, _ = small_arm
    gains = _random_gains(2, joints=3)

    def loss(g):
        m = bioimp.simulate(model, reference, g, n_steps=5, backend="mjx").metrics
        return jnp.mean(m["rmse"])

    def dots(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                yield eqn.params["precision"]
            for p in eqn.params.values():
                inner = getattr(p, "jaxpr", p)
                if hasattr(inner, "eqns"):
                    yield from dots(inner)

    for fn in (loss, jax.grad(loss)):
        found = list(dots(jax.make_jaxpr(fn)(gains).jaxpr))
        assert len(found) > 10
        highest = (jax.lax.Precision.HIGHEST, jax.lax.Precision.HIGHEST)
        assert all(p == highest for p in found), set(found)


def test_compiled_loop_calls_no_linear_algebra_library(small_arm):
    """The fused step is arithmetic only: no LAPACK/cuSOLVER/cuBLAS call left in the program
    (the small arm's loop: the step's code is the Baxter arm's, its mass matrix 3x3)."""
    model, reference, _ = small_arm
    gains = _random_gains(2, joints=3)
    fn = jax.jit(
        lambda g: bioimp.simulate(model, reference, g, n_steps=5, backend="mjx").metrics
    )
    hlo = fn.lower(gains).compile().as_text()
    assert "custom-call" not in hlo and "triangular-solve" not in hlo


@pytest.mark.parametrize(
    "steps",
    # 1000: CI's size (the per-configuration constant weighs more: ~170 B against ~140 at 2000)
    [pytest.param(2000, marks=pytest.mark.slow), 1000],
)
def test_default_blocks_keep_reverse_mode_under_200_bytes_per_config_step(
    baxter, reach_dmp, steps
):
    """The memory goal for `jax.grad` through a long loop, by XLA's own memory analysis, and
    the default blocks' point: the reverse pass stacks no per-step residuals. One gradient
    compile, ~70 s on 2 cores whatever the length (the scan body is compiled once)."""
    gains = _random_gains(4)

    def loss(g):
        m = bioimp.simulate(baxter, reach_dmp, g, n_steps=steps, backend="mjx").metrics
        return jnp.mean(m["rmse"]) + 1e-3 * jnp.mean(m["effort"])

    compiled = jax.jit(jax.grad(loss)).lower(gains).compile()
    per_config_step = compiled.memory_analysis().temp_size_in_bytes / (4 * steps)
    assert per_config_step <= 200, per_config_step
    # each step recomputed alone: no per-step stacks of its ~400 residual arrays, which cost the
    # blocks of 10 921 dynamic-update-slices in this program (68 with blocks of 1; BENCHMARKS.md)
    stores = compiled.as_text().count(" dynamic-update-slice(")
    assert stores < 200, stores


# two programs solve the same step in float32: an entry's rounding follows the size of the
# whole vector it is solved with (qacc of about 140 rad/s^2 beside one of 0.4 differed by
# 5.8e-6, 0.34 eps32 of the largest), so each field is held to 8 eps32 of its largest entry
# beside the relative tolerance
SAME_STEP_RTOL, SAME_STEP_SCALE = 1e-5, 8 * np.finfo(np.float32).eps


def _assert_same_fields(a, b, names):
    """Two MJX Data agree on ``names`` to float32 rounding of one step."""
    for name in names:
        want = np.asarray(getattr(b, name))
        np.testing.assert_allclose(
            np.asarray(getattr(a, name)),
            want,
            rtol=SAME_STEP_RTOL,
            atol=max(1e-6, SAME_STEP_SCALE * float(np.abs(want).max(initial=0.0))),
            err_msg=name,
        )


def test_own_smooth_force_with_a_wrench_equals_mjx_acceleration(baxter):
    """Without constraint rows the step sums the smooth force itself, the end-effector body's
    wrench through that body's Jacobian alone: one step with a wrench and torques equals MJX's
    own `fwd_acceleration` and `euler` (``damping_solve="mjx"``), and the wrench moves it."""
    mjx = mjx_backend.mjx
    plant = mjx_backend.Plant(baxter)
    assert not plant.has_constraints and plant.mx_advance is not None
    d = plant.d0.replace(qvel=jnp.asarray(np.linspace(-1, 1, baxter.nv), jnp.float32))
    # compiled, not run op by op: MJX's passes dispatched eagerly take seconds
    d = jax.jit(lambda d: mjx.fwd_velocity(plant.mx, mjx.fwd_position(plant.mx, d)))(d)
    ctrl = jnp.asarray(np.linspace(-5, 5, baxter.nu), jnp.float32)
    wrench = jnp.asarray([3.0, -2.0, 5.0, 0.4, -0.3, 0.2], jnp.float32)
    step = jax.jit(
        lambda w, solve: mjx_backend._physics_step(
            plant, plant.mx, plant.mx_advance, d, ctrl, w, None, solve
        ),
        static_argnums=1,
    )
    a, b = step(wrench, "unrolled"), step(wrench, "mjx")
    _assert_same_fields(a, b, ("qpos", "qvel", "qacc", "time"))
    free = step(None, "unrolled")
    assert float(jnp.abs(free.qacc - a.qacc).max()) > 1e-2


def test_unrolled_damping_step_with_active_limits_equals_mjx_euler(baxter):
    """One step past a joint limit (constraint rows active): state, qacc and warm start as MJX's."""
    import mujoco

    mjx = mjx_backend.mjx
    plant = mjx_backend.Plant(baxter, joint_limits="on")
    assert plant.has_constraints and plant.mx_advance is not None
    model = bioimp.sim.physics_model(baxter, "on")
    q = np.array(model.jnt_range[:, 1]) + 0.05  # every joint just past its upper limit
    ctrl = jnp.asarray(np.linspace(-5, 5, model.nu), jnp.float32)
    out = []
    # compiled, not run op by op: MJX's passes and its solver dispatched eagerly take seconds
    passes = jax.jit(
        lambda d: mjx.fwd_velocity(plant.mx, mjx.fwd_position(plant.mx, d))
    )
    for solve in ("unrolled", "mjx"):
        d = plant.d0.replace(qpos=jnp.asarray(q, plant.d0.qpos.dtype))
        step = jax.jit(
            lambda d, solve=solve: mjx_backend._physics_step(
                plant, plant.mx, plant.mx_advance, d, ctrl, None, None, solve
            )
        )
        out.append(step(passes(d)))
    a, b = out
    assert float(jnp.abs(b.qacc).max()) > 1.0  # the limits push back
    _assert_same_fields(a, b, ("qpos", "qvel", "qacc", "qacc_warmstart", "time"))
    # the switch the unrolled path relies on: it turns Euler's implicit damping (v / (1 + h d / I),
    # here done by the unrolled solve) into MuJoCo's explicit damping (v (1 - h d / I))
    damped = mujoco.MjModel.from_xml_string(
        '<mujoco><option integrator="Euler" timestep="0.01"/><worldbody><body><joint '
        'type="hinge" axis="0 0 1" damping="5"/><geom size=".1" mass="1"/></body>'
        "</worldbody></mujoco>"
    )
    ratio = 0.01 * 5 / 0.004  # h d / I, I = 2/5 m r^2 of the sphere
    for flags, want in (
        (0, 1 / (1 + ratio)),
        (mujoco.mjtDisableBit.mjDSBL_EULERDAMP, 1 - ratio),
    ):
        damped.opt.disableflags = flags
        data = mujoco.MjData(damped)
        data.qvel[0] = 1.0
        mujoco.mj_step(damped, data)
        assert float(data.qvel[0]) == pytest.approx(want, rel=1e-9), flags


def test_saturation_is_the_fraction_of_steps_with_a_motor_at_its_limit(
    baxter, reach_dmp
):
    """The metric against each backend's own trace of the motor torques, and MJX against C.

    With pi = 3000 the third configuration's torque chatters at its limit from about step 160
    on: whether a given step lands on the limit is decided by rounding. MJX in float32 and in
    float64 each differ from C in a third or more of those steps while the joint angles agree
    to 2e-5 rad, so the backends' fractions agree to SATURATION_ATOL, not to a step."""
    n = 400
    gains = adaptation.paper("pouring", pi=[1.2, 300.0, 3000.0])
    limits = bioimp.robots.torque_limits(baxter)
    runs = {
        backend: bioimp.simulate(
            baxter, reach_dmp, gains, n_steps=n, backend=backend, trace_every=1
        )
        for backend in ("mujoco", "mjx")
    }
    for run in runs.values():
        tau = np.asarray(run.traces["tau"])  # (3, n, 7)
        at_limit = np.any((tau <= limits[:, 0]) | (tau >= limits[:, 1]), axis=-1)
        # the same number of steps (MJX's metric is a float32 fraction)
        np.testing.assert_allclose(
            np.asarray(run.metrics["saturation"]), at_limit.mean(axis=-1), atol=0.5 / n
        )
    c, m = runs["mujoco"], runs["mjx"]
    assert c.metrics["saturation"][0] == 0.0 and c.metrics["saturation"][2] > 0.1
    np.testing.assert_allclose(
        np.asarray(m.metrics["saturation"]),
        c.metrics["saturation"],
        atol=SATURATION_ATOL,
    )
    np.testing.assert_allclose(np.asarray(m.traces["q"]), c.traces["q"], atol=1e-4)


@pytest.mark.parametrize("n_steps", [2.5, 0, -3, True])
def test_n_steps_must_be_a_positive_integer(baxter, reach_dmp, n_steps):
    with pytest.raises(BioimpError, match="n_steps: must be a positive integer"):
        bioimp.simulate(
            baxter,
            reach_dmp,
            adaptation.paper("pouring"),
            n_steps=n_steps,
            backend="mujoco",
        )


@pytest.mark.parametrize("backend", ["mujoco", "mjx"])
@pytest.mark.parametrize("reference", ["posture", "dmp"])
def test_n_steps_beyond_the_step_cap_is_refused_before_anything_is_built(
    baxter, reach_dmp, backend, reference
):
    """Task files and sweeps hold a run to the step cap; so does `simulate` (a posture
    reference of 1e11 steps would be a 5 TiB allocation), before any reference is built."""
    with pytest.raises(
        BioimpError, match="n_steps: 100,000,000,000 control steps, more"
    ):
        bioimp.simulate(
            baxter,
            NEUTRAL if reference == "posture" else reach_dmp,
            adaptation.paper("pouring"),
            n_steps=10**11,
            backend=backend,
        )


def test_the_c_backend_under_a_jax_transformation_is_refused_by_name(baxter, reach_dmp):
    """jax.grad (or jit) through the C backend, the CPU's default, names the backend that can
    be differentiated rather than failing inside numpy on a tracer."""
    base = adaptation.paper("pouring")

    def rmse(pi, backend):
        gains = dataclasses.replace(base, pi=pi)
        r = bioimp.simulate(baxter, reach_dmp, gains, n_steps=5, backend=backend)
        return r.metrics["rmse"]

    with pytest.raises(
        BioimpError, match=r"backend: JAX traces this call's gains.*backend=\"mjx\""
    ):
        jax.grad(rmse)(1.2, "mujoco")
    with pytest.raises(
        BioimpError, match=r"gains.pi: traced by JAX.*replace\(gains, pi=\.\.\.\)"
    ):
        jax.grad(
            lambda pi: (
                adaptation.make(7, **{**adaptation.PAPER_GAINS["pouring"], "pi": pi}).pi
            )
        )(1.2)
    with pytest.raises(BioimpError, match="backend: JAX traces this call's goal"):
        jax.jit(
            lambda goal: bioimp.simulate(
                baxter, reach_dmp, base, n_steps=5, goal=goal, backend="mujoco"
            ).metrics["rmse"]
        )(reach_dmp.goal)
    with pytest.raises(BioimpError, match="backend: JAX traces this call's force"):
        jax.grad(
            lambda f: bioimp.simulate(
                baxter,
                NEUTRAL,
                base,
                n_steps=5,
                force=f * jnp.ones((5, 3)),
                backend="mujoco",
            ).metrics["rmse"]
        )(1.0)
    # an explicit reference is read as numpy on either backend: traced, it is named
    for backend, message in (
        ("mujoco", "backend: JAX traces this call's reference"),
        ("mjx", "reference: a posture or trajectory is read as numpy values"),
    ):
        with pytest.raises(BioimpError, match=message):
            jax.grad(
                lambda q, b=backend: bioimp.simulate(
                    baxter, q * NEUTRAL, base, n_steps=5, backend=b
                ).metrics["rmse"]
            )(1.0)


def test_shape_messages_name_each_allowed_shape_once(baxter, reach_dmp):
    with pytest.raises(BioimpError) as err:
        bioimp.simulate(
            baxter,
            reach_dmp,
            adaptation.paper("pouring"),
            n_steps=10,
            backend="mujoco",
            tau=np.ones(3),
        )
    assert str(err.value) == "tau: expected () or (), got (3,)".replace(" or ()", "")


def _projection(grad, direction) -> float:
    """<grad, direction> over every leaf of two `Gains` pytrees."""
    return sum(
        float(jnp.sum(gv * dv))
        for gv, dv in zip(
            jax.tree_util.tree_leaves(grad),
            jax.tree_util.tree_leaves(direction),
            strict=True,
        )
    )


@pytest.mark.parametrize(
    "seed",
    [
        0,
        pytest.param(1, marks=pytest.mark.slow),
        pytest.param(2, marks=pytest.mark.slow),
    ],
)
def test_gradient_along_random_directions_in_gain_space(seed):
    """jax.grad w.r.t. every gain field, projected on a random direction, against a central
    difference along it (float64), on the small arm's task (MJX; the Baxter arm's MJX gradient
    is checked with a perturbed plant in test_plant.py). The gains stiffen the arm (beta x 10),
    so K leaves K_min and the law's every term has an effect; the relative error is held to
    1e-5, or to 4x the central difference's own error where that is larger. Along the first
    direction the float32 gradient (the precision fits run at) is held to 1e-2 of the float64
    difference."""
    task = bioimp.tasks.get(SMALL_ARM_TASK)
    with jax.enable_x64(True):
        model = task.model()  # a fresh model: a fresh float64 plant
        params = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float64), task.reference()
        )
        base = adaptation.make(
            model.nu,
            **{**task.gains, "beta": np.multiply(task.gains["beta"], 10.0)},
            k_init=5.0,
            u_init=0.1,
            dtype=jnp.float64,
        )
        rng = np.random.default_rng(seed)
        # each field moved by ~1 % of its size (gamma and mu belong to the original law only)
        direction = jax.tree_util.tree_map(
            lambda a: jnp.asarray(
                rng.normal(size=np.shape(a)) * (0.01 * np.abs(np.asarray(a)) + 1e-3)
            ),
            base,
        )
        direction = dataclasses.replace(
            direction,
            gamma=jnp.zeros_like(base.gamma),
            mu=jnp.zeros_like(base.mu),
        )

        def loss(g):
            m = bioimp.simulate(model, params, g, n_steps=150, backend="mjx").metrics
            return m["rmse"] + 1e-3 * m["effort"]

        grad = jax.grad(loss)(base)
        along = _projection(grad, direction)
        h = 1e-4
        moved = lambda t: jax.tree_util.tree_map(
            lambda b, d: b + t * d, base, direction
        )
        central = lambda h: (float(loss(moved(h))) - float(loss(moved(-h)))) / (2 * h)
        fd = central(h)
        # the difference's own error, from the same difference at h / 2: over 150 steps the
        # derivative along some directions is ~1e-8, where the loss's rounding (~1e-16 of
        # ~0.05, over 2h) is a few 1e-5 of it
        fd_error = abs(fd - central(h / 2))
        nonzero = [
            f
            for f in ("pi", "delta", "alpha", "beta", "a", "b", "k_init")
            if float(jnp.abs(getattr(grad, f)).max()) > 0
        ]
        assert len(nonzero) == 7, (
            nonzero
        )  # every field of the biomimetic law has an effect
        # but u_init: the first step starts on the reference (e = 0), where Eq. 26 relaxes u by
        # exp(-|eps|) = 1, i.e. to zero, whatever it was
        assert float(jnp.abs(grad.u_init).max()) == 0.0
    np.testing.assert_allclose(along, fd, rtol=1e-5, atol=4 * fd_error)
    if (
        seed == 0
    ):  # float32, as fits run: its autodiff against the float64 central difference
        base32, direction32 = (
            jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), t)
            for t in (base, direction)
        )
        model32 = task.model()  # a fresh model: a float32 plant
        params32 = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float32), task.reference()
        )

        def loss32(g):
            m = bioimp.simulate(
                model32, params32, g, n_steps=150, backend="mjx"
            ).metrics
            return m["rmse"] + 1e-3 * m["effort"]

        along32 = _projection(jax.grad(loss32)(base32), direction32)
        np.testing.assert_allclose(along32, fd, rtol=1e-2)


def _counted(fn, rule: str, passes: dict):
    """``fn``, counting in ``passes[rule]`` its calls made by the function named ``rule``."""

    def counted(*args, **kwargs):
        if sys._getframe(1).f_code.co_name == rule:
            passes[rule] = passes.get(rule, 0) + 1
        return fn(*args, **kwargs)

    return counted


@pytest.mark.parametrize("backend", JAX_BACKENDS)
def test_the_loops_step_is_batched_and_differentiated_in_one_pass(
    small_arm, backend, monkeypatch
):
    """`jax.lax.scan`'s rules find which parts of the carry vary under `jax.vmap`, carry a
    non-zero tangent under `jax.jvp`, or are linearized under `jax.grad`, by fixed points that
    pass over the step again each time a part turns out to vary that did not at the start. The
    loop's initial carry depends on the gains from the start, so each rule passes over the step
    once: simulate's vmap over configurations, the tangents' vmap of a fit's or a study's
    forward mode, the tangent itself, reverse mode's linearization (three passes each without).
    The rules are JAX's private functions; the test counts their calls from scan's rules."""
    from jax._src.interpreters import ad, batching

    passes = {}
    rules = (
        (batching, "batch_jaxpr", "_scan_batching_rule"),
        (ad, "jvp_jaxpr", "_scan_jvp"),
        (ad, "linearize_jaxpr", "_scan_linearize"),
    )
    for module, name, rule in rules:
        if not hasattr(module, name):
            pytest.skip(f"this JAX has no {module.__name__}.{name}")

        monkeypatch.setattr(module, name, _counted(getattr(module, name), rule, passes))
    # JAX caches each rule's result for a program: a fresh model gets simulate programs of its
    # own, and nothing is left from programs that other tests traced
    model = bioimp.tasks.get(SMALL_ARM_TASK).model()
    reference = small_arm[1]
    jax.clear_caches()
    gains = _random_gains(2, seed=3, joints=3)

    def score(scale, n_steps):
        g = dataclasses.replace(gains, alpha=gains.alpha * scale)
        m = bioimp.simulate(model, reference, g, n_steps=n_steps, backend=backend)
        return jnp.sum(m.metrics["rmse"] + m.metrics["effort"])

    tangents = jnp.eye(3, dtype=gains.alpha.dtype)
    jax.jit(
        lambda s: jax.vmap(lambda t: jax.jvp(lambda x: score(x, 5), (s,), (t,)))(
            tangents
        )
    ).trace(jnp.ones(3, gains.alpha.dtype))
    assert passes == {"_scan_batching_rule": 2, "_scan_jvp": 1}
    passes.clear()
    # a horizon of its own: JAX caches the tangent program of simulate's jit above
    jax.jit(jax.grad(lambda x: score(x, 6))).trace(jnp.ones(3, gains.alpha.dtype))
    assert passes == {"_scan_batching_rule": 1, "_scan_linearize": 1}
