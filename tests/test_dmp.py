"""The discrete DMP (paper Eqs. 1-6): reproduction, an independent oracle, transforms, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from bioimp import demos, dmp
from bioimp.errors import BioimpError

from .conftest import DT, NEUTRAL, REACH, xla_compiles


def _rmse(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def _reproduce(demo, **fit_options):
    params = dmp.fit(demo, DT, **fit_options)
    x, xd = jax.jit(dmp.rollout, static_argnums=1)(params, len(demo), DT)
    return params, np.asarray(x), np.asarray(xd)


# Reproduction bounds on the 3 s, 7-joint, 2000 Hz minimum-jerk-plus-sine demo (amplitude ~1 rad).
# With the paper's rules (centres even in s, LWR, tau = 1, alpha_s = 1) the phase is small late in
# the movement, so few basis functions cover it: 100 of them give ~2e-3 rad; plain least squares with
# centres even in time is limited by the Euler discretisation alone (~5e-5 rad).
PAPER_RULES_RMSE = 5e-3  # rad
LSTSQ_TIME_RMSE = 2e-4  # rad


def test_reproduces_demo_with_paper_rules(smooth_demo):
    _, x, xd = _reproduce(smooth_demo)
    assert _rmse(x, smooth_demo) < PAPER_RULES_RMSE
    assert _rmse(x[0], smooth_demo[0]) < 1e-6  # starts at the demo's start (float32)
    demo_velocity = np.gradient(smooth_demo, DT, axis=0)
    assert _rmse(xd, demo_velocity) < 10 * PAPER_RULES_RMSE  # rad/s


@pytest.mark.parametrize("method", ["lwr", "lstsq"])
@pytest.mark.parametrize("centres", ["phase", "time"])
def test_every_option_reproduces(smooth_demo, method, centres):
    _, x, _ = _reproduce(smooth_demo, method=method, centres=centres)
    assert _rmse(x, smooth_demo) < PAPER_RULES_RMSE


def test_least_squares_reaches_discretisation_floor(smooth_demo):
    _, x, _ = _reproduce(smooth_demo, method="lstsq", centres="time", n_basis=50)
    assert _rmse(x, smooth_demo) < LSTSQ_TIME_RMSE


def test_more_basis_functions_fit_better(smooth_demo):
    errors = [
        _rmse(_reproduce(smooth_demo, n_basis=n)[1], smooth_demo) for n in (20, 50, 100)
    ]
    assert errors[0] > errors[1] > errors[2]


def test_basis_rules():
    demo = demos.minimum_jerk(np.zeros(2), np.ones(2), 2.0, DT)
    p = dmp.fit(demo, DT, n_basis=5, overlap=0.5)
    c, h = np.asarray(p.centres), np.asarray(p.widths)
    np.testing.assert_allclose(
        c, np.linspace(1.0, np.exp(-2.0), 5), rtol=1e-6
    )  # even in s
    # neighbours cross at the overlap height
    np.testing.assert_allclose(np.exp(-h[:-1] * np.diff(c) ** 2), 0.5, rtol=1e-5)
    assert h[-1] == h[-2]
    pt = dmp.fit(demo, DT, n_basis=5, centres="time")
    np.testing.assert_allclose(
        np.log(np.asarray(pt.centres)), -np.linspace(0, 2.0, 5), atol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(p.d), 2 * np.sqrt(100.0)
    )  # d = 2 sqrt(k), Sec. 3.1.1


def test_phase_is_exact_and_shared():
    """Eq. 3 is advanced exactly: s(t) = exp(-alpha_s t / tau), one phase for every joint."""
    demo = demos.minimum_jerk(np.zeros(3), np.ones(3), 1.0, DT)
    p = dmp.fit(demo, DT, alpha_s=2.0, tau=0.5)
    state = dmp.initial_state(p)
    for _ in range(1000):
        state = dmp.step(p, state, DT)
    assert float(state.s) == pytest.approx(np.exp(-2.0 * 1000 * DT / 0.5), rel=1e-4)


@pytest.mark.parametrize("scheme", dmp.SCHEMES)
def test_rollout_is_step_after_step(smooth_demo, scheme):
    """`rollout` (phase, forcing and Eqs. 1-2 in separate passes) against `step` applied
    n times, float64: one program each, summed in other orders, so equal to rounding."""
    with jax.enable_x64(True):
        p = dmp.fit(smooth_demo, DT, n_basis=30)
        p = dataclasses.replace(
            p, goal=p.goal + 0.1
        )  # a new goal: Eq. 1's start term works
        n = 3000

        def by_step(p):
            def body(state, _):
                out = (state.x, dmp.velocity(p, state))
                return dmp.step(p, state, DT, scheme=scheme), out

            return jax.lax.scan(body, dmp.initial_state(p), None, length=n)[1]

        want = jax.jit(by_step)(p)
        got = dmp.rollout(p, n, DT, scheme=scheme)
        for a, b in zip(got, want, strict=True):
            assert a.shape == (n, smooth_demo.shape[1]) and a.dtype == jnp.float64
            np.testing.assert_allclose(
                a, b, rtol=0, atol=1e-12 * float(jnp.abs(b).max())
            )


@pytest.mark.parametrize("scheme", dmp.SCHEMES)
def test_the_float64_host_rollout_is_the_rollout(smooth_demo, scheme):
    """`rollout_f64` (XLA:CPU, one step an iteration) of a float32 fit against `rollout` of the
    same values in float64: equal to rounding, float64 numpy arrays, whatever JAX's default."""
    p = dmp.fit(smooth_demo, DT, n_basis=30)
    p = dataclasses.replace(p, goal=p.goal + 0.1)
    assert p.x0.dtype == jnp.float32
    got = dmp.rollout_f64(p, 3000, DT, scheme=scheme)
    with jax.enable_x64(True):
        p64 = jax.tree_util.tree_map(
            lambda a: jnp.asarray(np.asarray(a, np.float64)), p
        )
        want = jax.jit(dmp.rollout, static_argnums=1, static_argnames="scheme")(
            p64, 3000, DT, scheme=scheme
        )
    for a, b in zip(got, want, strict=True):
        assert isinstance(a, np.ndarray) and a.dtype == np.float64
        assert a.shape == (3000, smooth_demo.shape[1])
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * float(np.abs(b).max()))
    with pytest.raises(BioimpError, match="n_steps"):
        dmp.rollout_f64(p, 0, DT)
    with pytest.raises(BioimpError, match="dt"):
        dmp.rollout_f64(p, 10, -DT)
    with pytest.raises(BioimpError, match="scheme"):
        dmp.rollout_f64(p, 10, DT, scheme="rk4")


def test_explicit_euler_step_matches_eq_1():
    """One `step` against Eqs. 1-2 written out by hand (explicit Euler, the default scheme)."""
    demo = demos.reach_with_detour(np.zeros(2), [0.5, -0.3], 1.0, DT, amplitude=0.1)
    p = dmp.fit(demo, DT, n_basis=4)
    state = dmp.DMPState(
        x=jnp.array([0.1, -0.2]), y=jnp.array([0.3, 0.05]), s=jnp.array(0.7)
    )
    new = dmp.step(p, state, DT)
    k, d, tau, g, x0 = (np.asarray(a, float) for a in (p.k, p.d, p.tau, p.goal, p.x0))
    psi = np.exp(-np.asarray(p.widths) * (0.7 - np.asarray(p.centres)) ** 2)
    f = np.asarray(p.weights) @ psi * 0.7 / psi.sum()  # Eq. 4
    y_dot = (
        k * (g - [0.1, -0.2]) - d * np.array([0.3, 0.05]) - k * (g - x0) * 0.7 + k * f
    ) / tau
    np.testing.assert_allclose(np.asarray(new.y), [0.3, 0.05] + DT * y_dot, rtol=1e-5)
    np.testing.assert_allclose(
        np.asarray(new.x),
        np.array([0.1, -0.2]) + DT * np.array([0.3, 0.05]) / tau,
        rtol=1e-6,
    )


# ---- the independent oracle: movement_primitives' DMP in the same formulation

# movement_primitives writes Eq. 1 as  T^2 x'' = alpha_y (beta_y (g - x) - T x' - beta_y (g - x0) z) + f
# (smooth_scaling=True), so with T = tau: k = alpha_y beta_y, d = alpha_y and its f is k times ours.
# It fixes alpha_z = -ln(0.01) over the execution time T, centres even in time, overlap 0.8, plain
# (ridge) least squares, and zeroes the demo's last velocity and acceleration; its Euler step is
# semi-implicit with the phase taken at the end of the step. Those last two differ from bioimp by
# O(dt), which bounds the trajectory difference below (a wrong term in Eq. 1 gives > 1e-2 rad).
ORACLE_TRAJECTORY_TOL = 1e-3  # rad, on a ~1 rad movement
ORACLE_WEIGHT_RTOL = 1e-3  # relative to the largest weight


def test_against_movement_primitives():
    from movement_primitives import dmp as mp_dmp

    demo = demos.reach_with_detour(NEUTRAL, NEUTRAL + REACH, 2.0, DT, amplitude=0.2)
    times = DT * np.arange(len(demo))
    k, n_basis = 100.0, 25
    alpha_y = 2 * np.sqrt(k)
    oracle = mp_dmp.DMP(
        7,
        execution_time=times[-1],
        dt=DT,
        n_weights_per_dim=n_basis,
        int_dt=DT,
        smooth_scaling=True,
        alpha_y=alpha_y,
        beta_y=k / alpha_y,
    )
    oracle.imitate(times, demo)
    _, oracle_x = oracle.open_loop(step_function="euler")
    oracle_x = oracle_x[: len(demo)]

    params = dmp.fit(
        demo,
        DT,
        n_basis=n_basis,
        k=k,
        tau=times[-1],
        alpha_s=-np.log(0.01),
        centres="time",
        overlap=0.8,
        method="lstsq",
    )
    np.testing.assert_allclose(
        np.asarray(params.centres), oracle.forcing_term.centers, rtol=1e-6
    )
    np.testing.assert_allclose(
        np.asarray(params.widths), oracle.forcing_term.widths, rtol=1e-5
    )
    oracle_w = oracle.forcing_term.weights_
    assert (
        np.abs(k * np.asarray(params.weights) - oracle_w).max()
        < ORACLE_WEIGHT_RTOL * np.abs(oracle_w).max()
    )
    for scheme in dmp.SCHEMES:
        x, _ = dmp.rollout(params, len(demo), DT, scheme=scheme)
        assert np.abs(np.asarray(x) - oracle_x).max() < ORACLE_TRAJECTORY_TOL


# ---- generalisation: goal change, temporal scaling, start equal to goal


def test_goal_change_reaches_new_goal(smooth_demo):
    params = dmp.fit(smooth_demo, DT)
    new_goal = np.asarray(params.goal) + 0.3
    x, xd = dmp.rollout(params, len(smooth_demo) + 8000, DT, goal=new_goal)
    np.testing.assert_allclose(np.asarray(x)[-1], new_goal, atol=2e-3)
    assert np.abs(np.asarray(x)[0] - smooth_demo[0]).max() < 1e-6
    # no jump at the start: the first velocities stay as small as the demo's
    assert np.abs(np.asarray(xd)[:20]).max() < 0.05


def test_temporal_scaling_slows_movement(smooth_demo):
    params = dmp.fit(smooth_demo, DT)
    n = len(smooth_demo)
    slow, _ = dmp.rollout(params, 2 * n - 1, DT, tau=2.0 * params.tau)
    # the same path at half speed: sample 2i of the slow run is sample i of the normal run
    normal, _ = dmp.rollout(params, n, DT)
    assert _rmse(np.asarray(slow)[::2], normal) < 2e-3


def test_start_equal_to_goal_does_not_blow_up():
    demo = (
        demos.detour(4001, amplitude=np.full(7, 0.3)) + NEUTRAL
    )  # a loop back to the start
    params = dmp.fit(demo, DT)
    x, _xd = dmp.rollout(params, len(demo), DT)
    assert np.all(np.isfinite(np.asarray(x)))
    assert _rmse(x, demo) < PAPER_RULES_RMSE
    still = dmp.fit(np.tile(NEUTRAL, (100, 1)), DT)  # no movement at all
    x, _ = dmp.rollout(still, 100, DT)
    np.testing.assert_allclose(np.asarray(x), np.tile(NEUTRAL, (100, 1)), atol=1e-6)


# ---- transforms


def test_jit_and_vmap_match_eager(smooth_demo):
    params = dmp.fit(smooth_demo, DT, n_basis=30)
    n = 2000
    eager = dmp.rollout(params, n, DT)
    jitted = jax.jit(dmp.rollout, static_argnums=1)(params, n, DT)
    # eager and jitted are two compiled programs: XLA may fuse and round each of the 2000
    # float32 steps differently; an ulp a step, in a random walk, stays within ~sqrt(2000) ulps
    rollout_tol = 64 * np.finfo(np.float32).eps
    np.testing.assert_allclose(
        np.asarray(eager[0]), np.asarray(jitted[0]), rtol=rollout_tol, atol=rollout_tol
    )
    goals = np.asarray(params.goal) + np.linspace(-0.2, 0.2, 4)[:, None]
    batched, _ = jax.vmap(lambda g: dmp.rollout(params, n, DT, goal=g))(goals)
    for i, goal in enumerate(goals):
        single, _ = dmp.rollout(params, n, DT, goal=goal)
        np.testing.assert_allclose(
            np.asarray(batched[i]), np.asarray(single), rtol=1e-6, atol=1e-6
        )
    taus = jnp.array([0.8, 1.0, 1.5])
    by_tau, _ = jax.jit(jax.vmap(lambda t: dmp.rollout(params, n, DT, tau=t)))(taus)
    single, _ = dmp.rollout(params, n, DT, tau=1.5)
    np.testing.assert_allclose(
        np.asarray(by_tau[2]), np.asarray(single), rtol=1e-6, atol=1e-6
    )


def test_params_are_a_pytree(smooth_demo):
    params = dmp.fit(smooth_demo, DT, n_basis=10)
    leaves = jax.tree_util.tree_leaves(params)
    assert len(leaves) == len(dataclasses.fields(dmp.DMPParams))
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.tau = 2.0  # type: ignore[misc]


def test_float64_mode(smooth_demo):
    with jax.enable_x64(True):
        params = dmp.fit(smooth_demo, DT, method="lstsq", centres="time", n_basis=50)
        assert params.weights.dtype == jnp.float64
        x, _ = dmp.rollout(params, len(smooth_demo), DT)
        assert x.dtype == jnp.float64
        assert _rmse(x, smooth_demo) < LSTSQ_TIME_RMSE


# ---- bad input


@pytest.mark.parametrize(
    "demo, dt, message",
    [
        (np.zeros(100), DT, "2-D array"),
        (np.zeros((2, 7)), DT, "at least 3 samples"),
        (
            np.where(np.arange(700).reshape(100, 7) == 350, np.nan, 0.0),
            DT,
            "NaN or inf",
        ),
        (np.zeros((100, 7)), -DT, "positive sample period"),
        (
            np.zeros((100, 7)),
            DT * np.arange(99),
            "99 sample times given for a demo of 100",
        ),
        (
            np.zeros((100, 7)),
            np.r_[0.0, np.cumsum(np.full(99, DT))] ** 1.5,
            "evenly spaced",
        ),
    ],
)
def test_bad_demo_is_rejected(demo, dt, message):
    with pytest.raises(BioimpError, match=message):
        dmp.fit(demo, dt)


@pytest.mark.parametrize(
    "option, message",
    [
        ({"centres": "log"}, "centres"),
        ({"method": "gmr"}, "method"),
        ({"n_basis": 1}, "n_basis"),
        ({"overlap": 1.5}, "overlap"),
        ({"k": -1.0}, "k: must be positive"),
        (
            {"k": [1.0, 2.0, 3.0]},
            r"k: a scalar or one value per joint \(7\), got shape \(3,\)",
        ),
        ({"d": [1.0, 2.0]}, "d: a scalar or one value per joint"),
        (
            {"regularization": float("nan")},
            "regularization: must be a finite number >= 0",
        ),
        ({"velocities": np.zeros((5, 7))}, "velocities: shape"),
    ],
)
def test_bad_option_is_rejected(smooth_demo, option, message):
    with pytest.raises(BioimpError, match=message):
        dmp.fit(smooth_demo[:100], DT, **option)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"n_steps": -1}, "n_steps: must be a positive integer, got -1"),
        ({"n_steps": 2.7}, "n_steps: must be a positive integer, got 2.7"),
        ({"n_steps": 10, "dt": -0.001}, "dt: must be a positive sample period"),
        ({"n_steps": 10, "tau": 0.0}, "tau: must be a finite number > 0 s"),
        (
            {"n_steps": 10, "goal": np.zeros(3)},
            r"goal: expected a scalar or \(7,\), got \(3,\)",
        ),
        ({"n_steps": 10, "x0": [np.nan] * 7}, "x0: must be finite"),
    ],
)
def test_bad_rollout_arguments_are_named(smooth_demo, kwargs, message):
    params = dmp.fit(smooth_demo[:100], DT)
    with pytest.raises(BioimpError, match=message):
        dmp.rollout(params, kwargs.pop("n_steps"), kwargs.pop("dt", DT), **kwargs)


def test_sample_times_accepted(smooth_demo):
    a = dmp.fit(smooth_demo, DT)
    b = dmp.fit(smooth_demo, DT * np.arange(len(smooth_demo)))
    np.testing.assert_allclose(np.asarray(a.weights), np.asarray(b.weights), rtol=1e-6)


def test_unknown_scheme_is_rejected(smooth_demo):
    params = dmp.fit(smooth_demo[:100], DT)
    with pytest.raises(BioimpError, match="scheme"):
        dmp.rollout(params, 10, DT, scheme="rk4")


def test_a_goal_of_traced_joint_values_is_taken(smooth_demo):
    """with_task builds its checks on the array the values make: a list of traced joint values
    (one traced array) is differentiated through, and a one-element k broadcasts."""
    params = dmp.fit(smooth_demo[:100], DT, k=[100.0])
    goal = [float(v) for v in np.asarray(params.goal)]

    def end(g0):
        x, _ = dmp.rollout(params, 50, DT, goal=[g0, *goal[1:]])
        return x[-1, 0]

    assert float(jax.grad(end)(goal[0])) > 0


def test_fit_runs_no_xla_program(smooth_demo):
    """Stage 1 is numpy; its parameters are cast on the host and copied to the device, with no
    XLA program compiled (29 basis functions: a shape no other test fits)."""
    with xla_compiles() as compiles:
        params = dmp.fit(smooth_demo, DT, n_basis=29)
    assert compiles == []
    assert params.weights.shape == (smooth_demo.shape[1], 29)
    assert params.weights.dtype == jnp.result_type(float)
    assert not params.tau.weak_type
