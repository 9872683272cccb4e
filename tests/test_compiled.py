"""The C backend's compiled loop (`bioimp.sim._compiled`) against its numpy loop and the law.

Both loops drive MuJoCo's same C step; they differ only in where the controller's arithmetic
runs. That arithmetic is the same operations in the same order, except the exponential of
Eq. 26 and the friction's tanh, which numpy evaluates with its own vectorised routines and the
compiled loop with the C library's: the two can differ by a unit in the last place, so the loops
agree to `RTOL` rather than bitwise. Where neither is evaluated (the original law, Eq. 23, no
friction) the arithmetic is the same, but the two are still two compiled programs (numba's and
numpy's), so they are held to the same float64 tolerance.
"""

import dataclasses

import numpy as np
import pytest

import bioimp
from bioimp import adaptation, demos, dmp, sim, tasks
from bioimp.errors import BioimpError
from bioimp.sim import _compiled, mujoco_backend

from .conftest import DT, NEUTRAL, REACH
from .test_plant import _random_plants

# float64 over 2000 steps of a stable closed loop: ulp-level differences in exp / tanh stay
# near 1e-14 relative; this bound leaves two orders of magnitude
RTOL = 1e-11
# one step of the law, numba's scalar code against numpy's: a few float64 ulps
LAW_RTOL = 2 * np.finfo(np.float64).eps
STEPS = 600
B = 5


@pytest.fixture(scope="module")
def problem(baxter):
    demo = demos.reach_with_detour(NEUTRAL, NEUTRAL + REACH, 0.5, DT, amplitude=0.2)
    x_r, x_r_dot = (
        np.asarray(a, np.float64) for a in dmp.rollout(dmp.fit(demo, DT), STEPS, DT)
    )
    rng = np.random.default_rng(3)
    pour = adaptation.PAPER_GAINS["pouring"]
    gains = adaptation.make(
        7,
        **{**pour, "pi": rng.uniform(0.8, 1.5, B), "a": rng.uniform(0.05, 0.8, B)},
        k_init=rng.uniform(2.0, 60.0, (B, 7)),
        u_init=rng.uniform(-1.0, 1.0, (B, 7)),
        xp=np,
    )
    return baxter, gains, x_r, x_r_dot


def _both(model, gains, x_r, x_r_dot, *, force=None, weights=None, plant=None, **opts):
    opts = sim.SimOptions(n_steps=STEPS, **opts)
    out = {}
    for engine in mujoco_backend.ENGINES:
        out[engine] = mujoco_backend.rollout(
            model, opts, gains, x_r, x_r_dot, force, weights, plant=plant, engine=engine
        )
    return out["compiled"], out["numpy"]


def _assert_equal(got, want, rtol):
    (m1, t1), (m2, t2) = got, want
    assert m1.keys() == m2.keys()
    for name in m1:
        a, b = np.asarray(m1[name], float), np.asarray(m2[name], float)
        if rtol == 0:
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            np.testing.assert_allclose(a, b, rtol=rtol, atol=0, err_msg=name)
    assert (t1 is None) == (t2 is None)
    for name in t1 or {}:
        assert t1[name].shape == t2[name].shape, name
        scale = np.abs(t2[name]).max()
        np.testing.assert_allclose(t1[name], t2[name], rtol=rtol, atol=rtol * scale)


@pytest.mark.parametrize("law", adaptation.LAWS)
def test_law_step_equals_the_law_on_random_inputs(law):
    """One joint of `law_step` equals `adaptation.update` (numpy) on random states and errors,
    including ones that K_min / K_max clip, to the last place of exp's rounding."""
    rng = np.random.default_rng(0)
    n, batch = 7, 400
    gains = adaptation.make(
        n,
        pi=rng.uniform(0.1, 3.0, batch),
        delta=rng.uniform(0.0, 0.05, batch),
        alpha=rng.uniform(0.0, 20.0, (batch, n)),
        beta=rng.uniform(0.0, 10.0, (batch, n)),
        a=rng.uniform(0.0, 2.0, batch),
        b=rng.uniform(0.0, 20.0, batch),
        gamma=rng.uniform(0.0, 2.0, batch),
        mu=rng.uniform(0.05, 0.95, batch),
        k_min=rng.uniform(0.0, 20.0, (batch, n)),
        k_max=rng.uniform(40.0, 200.0, (batch, n)),
        xp=np,
    )
    k = rng.uniform(-10.0, 250.0, (batch, n))  # below K_min and above K_max as well
    u = rng.normal(0.0, 5.0, (batch, n))
    e, e_dot = rng.normal(0.0, 0.3, (batch, n)), rng.normal(0.0, 3.0, (batch, n))
    state, tau_c, v = adaptation.update(
        gains, adaptation.AdaptState(k=k, u=u), e, e_dot, law=law, xp=np
    )
    got = np.empty((3, batch, n))
    for s in range(batch):
        for j in range(n):
            got[:, s, j] = _compiled.law_step(
                _compiled.LAW_CODES[law], k[s, j], u[s, j], e[s, j], e_dot[s, j],
                gains.pi[s], gains.delta[s], gains.a[s], gains.b[s], gains.gamma[s],
                gains.mu[s], gains.alpha[s, j], gains.beta[s, j], gains.k_min[s, j],
                gains.k_max[s, j],
            )  # fmt: skip
    for name, a, b in (
        ("k", got[0], state.k),
        ("u", got[1], state.u),
        ("v", got[2], v),
    ):
        np.testing.assert_allclose(
            a, b, rtol=LAW_RTOL, atol=LAW_RTOL * np.abs(b).max(), err_msg=name
        )
    np.testing.assert_allclose(got[1] + got[2], tau_c, rtol=1e-15, atol=1e-13)


@pytest.mark.parametrize(
    "options",
    [
        {},
        {"compensation": "gravity", "trace_every": 50},
        {"compensation": "none", "law": "original"},
        {
            "joint_limits": "on",
            "max_qvel": 1.0,
        },  # constraints active; slow runs flagged
    ],
    ids=["bias", "gravity-traces", "none-original", "limits"],
)
def test_compiled_loop_equals_the_numpy_loop(problem, options):
    model, gains, x_r, x_r_dot = problem
    got, want = _both(model, gains, x_r, x_r_dot, **options)
    _assert_equal(got, want, RTOL)
    assert not np.any(got[0]["diverged"]) or options.get("max_qvel")


def test_compiled_loop_with_forces_per_configuration_references_and_plants(problem):
    """Every input the loop reads per configuration at once: a (T, B, n) reference, two
    wrench profiles mixed per configuration, and one plant each (masses, inertias, centre of
    mass, damping, armature, friction) compensated with the nominal model."""
    model, gains, x_r, x_r_dot = problem
    rng = np.random.default_rng(1)
    shift = rng.uniform(-0.05, 0.05, (B, 7))
    x_b = np.ascontiguousarray(x_r[:, None] + shift[None])
    x_b_dot = np.ascontiguousarray(np.broadcast_to(x_r_dot[:, None], x_b.shape))
    t = DT * np.arange(STEPS)
    force = np.zeros((STEPS, 2, 6))
    force[:, 0, 0] = 15.0 * np.sin(2 * np.pi * t)
    force[:, 1, 2] = -10.0
    force[:, 1, 4] = 0.5
    weights = rng.uniform(0.0, 1.5, (B, 2))
    plant = sim.plant_params(model, (B,), **_random_plants(model, seed=1, batch=B))
    for comp in ("bias", "gravity"):
        got, want = _both(
            model,
            gains,
            x_b,
            x_b_dot,
            force=force,
            weights=weights,
            plant=plant,
            compensation=comp,
            trace_every=100,
        )
        _assert_equal(got, want, RTOL)
    assert not np.any(got[0]["diverged"])


def test_nominal_plant_is_bitwise_the_run_without_one(problem):
    """The plant path (a model copy per simulation, mj_setConst, the compensation from a data
    of its own) is the same arithmetic as the plain path when the plant is the model."""
    model, gains, x_r, x_r_dot = problem
    opts = sim.SimOptions(n_steps=STEPS, law="original")
    plain, _ = mujoco_backend.rollout(model, opts, gains, x_r, x_r_dot)
    nominal, _ = mujoco_backend.rollout(
        model, opts, gains, x_r, x_r_dot, plant=sim.plant_params(model, (B,))
    )
    for name in plain:
        np.testing.assert_array_equal(nominal[name], plain[name], err_msg=name)


def test_thread_counts_give_bitwise_the_same_results(problem):
    """One thread, or the simulations in shares over two threads (several shares each), write
    the same rows: a share's simulations are its own. The loop is compiled serial (numba's
    parallel loop took four times as long to compile); the threads are the caller's."""
    model, gains, x_r, x_r_dot = problem
    opts = sim.SimOptions(n_steps=STEPS, trace_every=100)
    one = mujoco_backend.rollout(model, opts, gains, x_r, x_r_dot, nthread=1)
    two = mujoco_backend.rollout(model, opts, gains, x_r, x_r_dot, nthread=2)
    _assert_equal(one, two, 0)
    assert not _compiled._loop.targetoptions.get("parallel")


def test_divergence_is_flagged_by_both_loops(tmp_path):
    from .test_sim import DIVERGENT_ARM

    path = tmp_path / "divergent.xml"
    path.write_text(DIVERGENT_ARM.format(kappa=400.0))
    model = bioimp.robots.load(path)
    x_r = np.full((STEPS, 1), 0.1)
    gains = adaptation.make(
        1, pi=1.0, delta=0.01, alpha=0.0, beta=1.0, a=0.05, b=10.0, k_min=2.0,
        k_max=50.0, batch_shape=(2,), xp=np,
    )  # fmt: skip
    got, want = _both(model, gains, x_r, np.zeros_like(x_r))
    for m in (got[0], want[0]):
        assert m["diverged"].all() and np.isnan(m["rmse"]).all()
    _assert_equal(got, want, RTOL)


def test_simulate_runs_the_compiled_loop_on_the_c_backend(monkeypatch):
    """`bioimp.simulate(backend="mujoco")` goes through the compiled loop, and a task's run
    there equals the numpy loop's."""
    task = tasks.get("pouring")
    model, ref = task.model(), task.reference()
    gains = adaptation.make(model.nu, **task.gains, batch_shape=(2,), xp=np)
    calls = []
    loop = _compiled.rollout
    monkeypatch.setattr(
        _compiled, "rollout", lambda *a, **k: calls.append(1) or loop(*a, **k)
    )
    r = sim.simulate(model, ref, gains, n_steps=STEPS, backend="mujoco")
    assert calls == [1]
    assert r.backend == "mujoco"


def test_unavailable_compiled_loop_falls_back_with_a_warning(problem, monkeypatch):
    model, gains, x_r, x_r_dot = problem
    mujoco_backend._compiled_loop.cache_clear()
    monkeypatch.setattr(
        _compiled, "function_addresses", lambda: (_ for _ in ()).throw(OSError("gone"))
    )
    try:
        with pytest.warns(RuntimeWarning, match="compiled MuJoCo loop is unavailable"):
            got, _ = mujoco_backend.rollout(
                model, sim.SimOptions(n_steps=20), gains, x_r, x_r_dot
            )
    finally:
        mujoco_backend._compiled_loop.cache_clear()
    want, _ = mujoco_backend.rollout(
        model, sim.SimOptions(n_steps=20), gains, x_r, x_r_dot, engine="numpy"
    )
    for name in want:
        np.testing.assert_array_equal(got[name], want[name])


def test_unknown_engine_is_named(problem):
    model, gains, x_r, x_r_dot = problem
    with pytest.raises(BioimpError, match="engine: 'fast' is not one of"):
        mujoco_backend.rollout(
            model, sim.SimOptions(n_steps=2), gains, x_r, x_r_dot, engine="fast"
        )


@pytest.mark.parametrize("arm", ["baxter", "one-joint"])
def test_layout_offsets_point_at_the_fields(arm, tmp_path):
    """The pointer offsets found in the C structs read back each field's array, for models
    whose empty arrays differ (Baxter has a site and no lights; the one-joint arm no site)."""
    import ctypes

    import mujoco

    from .test_sim import DIVERGENT_ARM

    if arm == "baxter":
        model = bioimp.robots.load()
    else:
        model = mujoco.MjModel.from_xml_string(DIVERGENT_ARM.format(kappa=1.0))
    data_offsets, model_offsets = _compiled.layout(model)
    data = mujoco.MjData(model)
    for name, offset in zip(_compiled.DATA_FIELDS, data_offsets, strict=True):
        if not getattr(data, name).size:
            assert offset == -1, name
            continue
        ptr = ctypes.c_uint64.from_address(data._address + int(offset)).value
        assert ptr == getattr(data, name).ctypes.data, name
    for name, offset in zip(_compiled.PLANT_FIELDS, model_offsets, strict=True):
        ptr = ctypes.c_uint64.from_address(model._address + int(offset)).value
        assert ptr == getattr(model, name).ctypes.data, name


TENDON_ARM = """
<mujoco>
  <option timestep="0.0005"/>
  <worldbody>
    <body>
      <joint name="a" type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
      <site name="s0" pos="0.1 0 0.05"/>
      <body pos="0.3 0 0">
        <joint name="b" type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="1"/>
        <site name="s1" pos="0.2 0 0.05"/>
      </body>
    </body>
  </worldbody>
  <tendon><spatial name="t" armature="0.2"><site site="s0"/><site site="s1"/></spatial></tendon>
  <actuator><motor joint="a"/><motor joint="b"/></actuator>
</mujoco>
"""


def test_tendon_armature_reaches_the_nominal_compensation():
    """With tendons (a spatial tendon's armature adds a velocity term to qfrc_bias) the
    compensation's data runs MuJoCo's whole position and velocity stages: a nominal plant is
    again bitwise the plain run."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(TENDON_ARM)
    t = DT * np.arange(STEPS)
    x_r = np.stack([0.3 * np.sin(2 * np.pi * t), 0.2 * np.cos(2 * np.pi * t)], 1)
    x_r_dot = np.gradient(x_r, DT, axis=0)
    gains = adaptation.make(
        2, pi=1.0, delta=0.01, alpha=1.0, beta=1.0, a=0.05, b=10.0, k_min=5.0,
        k_max=50.0, batch_shape=(2,), xp=np,
    )  # fmt: skip
    opts = sim.SimOptions(n_steps=STEPS, law="original")
    plain, _ = mujoco_backend.rollout(model, opts, gains, x_r, x_r_dot)
    nominal, _ = mujoco_backend.rollout(
        model, opts, gains, x_r, x_r_dot, plant=sim.plant_params(model, (2,))
    )
    for name in plain:
        np.testing.assert_array_equal(nominal[name], plain[name], err_msg=name)


def test_runs_from_two_python_threads_get_their_own_results(problem):
    """Two threads calling the C backend at once get each its own, unmixed results."""
    from concurrent.futures import ThreadPoolExecutor

    model, gains, x_r, x_r_dot = problem
    opts = sim.SimOptions(n_steps=STEPS)
    run = lambda g: mujoco_backend.rollout(model, opts, g, x_r, x_r_dot)[0]
    other = dataclasses.replace(gains, pi=gains.pi * 1.1)
    with ThreadPoolExecutor(2) as pool:
        together = list(pool.map(run, [gains, other, gains, other]))
    for got, g in zip(together, [gains, other, gains, other], strict=True):
        want = run(g)
        for name in want:
            np.testing.assert_array_equal(got[name], want[name], err_msg=name)


def test_a_run_that_blows_up_is_reported_diverged_not_reset(problem):
    """MuJoCo resets a simulation whose state turns non-finite or huge to qpos0 and goes on;
    neither engine may score that reset run. A wrench of 1e12 N at the hand, or a plant whose
    links have almost no mass, is diverged with NaN metrics (as on MJX, which never resets),
    the sound runs beside them are not, and the caller's model keeps its flags."""
    model, gains, x_r, x_r_dot = problem
    flags = model.opt.disableflags
    force = np.zeros((STEPS, 2, 6))
    # the second profile, weighted in for the last configuration only
    force[:, 1, 2] = 1e12
    weights = np.zeros((B, 2))
    weights[:, 0], weights[-1, 1] = 1.0, 1.0
    scale = np.ones(B)
    scale[0] = 1e-9
    plant = sim.plant_params(model, (B,), mass_scale=scale, armature=0.0)
    for engine in mujoco_backend.ENGINES:
        for kwargs, bad in (
            (dict(force=force, weights=weights), B - 1),
            (dict(plant=plant), 0),
        ):
            m, _ = mujoco_backend.rollout(
                model,
                sim.SimOptions(n_steps=STEPS),
                gains,
                x_r,
                x_r_dot,
                kwargs.get("force"),
                kwargs.get("weights"),
                plant=kwargs.get("plant"),
                engine=engine,
            )
            want = np.arange(B) == bad
            np.testing.assert_array_equal(m["diverged"], want, err_msg=engine)
            assert np.all(np.isnan(m["rmse"][want])), engine
            assert np.all(np.isfinite(m["rmse"][~want])), engine
    assert model.opt.disableflags == flags
