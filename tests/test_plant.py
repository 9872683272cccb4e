"""A simulated arm that differs from the model the controller compensates with (`sim.plant_params`)."""

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import bioimp
from bioimp import adaptation, robots, sim, tasks
from bioimp.errors import BioimpError

B, STEPS = 4, 400


@pytest.fixture(scope="module")
def pouring():
    task = tasks.get("pouring")
    return task.model(), task.reference(), task.gains


def _random_plants(model, seed=0, batch=B):
    """`sim.plant_params` perturbations of every kind, one random plant per configuration."""
    rng = np.random.default_rng(seed)
    return dict(
        mass_scale=rng.uniform(0.8, 1.25, (batch, model.nbody)),
        damping=rng.uniform(0.3, 1.5, (batch, model.nv)),
        armature=rng.uniform(0.01, 0.06, (batch, model.nv)),
        friction=rng.uniform(0.0, 0.5, (batch, model.nv)),
        payload_mass=rng.uniform(0.0, 1.0, batch),
        com_offset=rng.uniform(-0.05, 0.05, (batch, 3)),
    )


def test_the_nominal_plant_gives_todays_results(small_arm):
    """No perturbation given as a plant: bitwise the run without one on the C backend (the
    compensation from a second batch of the same model is the same arithmetic); on MJX within
    float32 rounding of the other program (on the small arm: the property is the plant's)."""
    model, ref, gains = small_arm
    g = adaptation.make(model.nu, **gains, batch_shape=(B,), xp=np)
    plain = sim.simulate(model, ref, g, n_steps=STEPS, backend="mujoco").metrics
    same = sim.simulate(
        model,
        ref,
        g,
        n_steps=STEPS,
        backend="mujoco",
        plant=sim.plant_params(model, (B,)),
    ).metrics
    for name in plain:
        np.testing.assert_array_equal(plain[name], same[name], err_msg=name)
    g32 = adaptation.make(model.nu, **gains, batch_shape=(B,), dtype=np.float32)
    nominal32 = sim.plant_params(model, (B,), dtype=np.float32)
    mjx_plain = sim.simulate(model, ref, g32, n_steps=STEPS, backend="mjx").metrics
    mjx_same = sim.simulate(
        model, ref, g32, n_steps=STEPS, backend="mjx", plant=nominal32
    ).metrics
    for name in ("rmse", "effort", "max_abs_error"):
        np.testing.assert_allclose(
            np.asarray(mjx_same[name]),
            np.asarray(mjx_plain[name]),
            rtol=1e-5,
            err_msg=name,
        )


@pytest.mark.parametrize("backend", ("mjx", "chain"))
def test_parity_mjx_vs_c_with_random_plants(pouring, backend):
    """Every plant field perturbed at random, one plant per configuration: each JAX backend
    (float32) against the C engine (float64), as strict as the nominal parity test (1e-3
    relative)."""
    model, ref, gains = pouring
    kwargs = _random_plants(model)
    g = adaptation.make(model.nu, **gains, batch_shape=(B,), xp=np)
    g32 = adaptation.make(model.nu, **gains, batch_shape=(B,), dtype=np.float32)
    c = sim.simulate(
        model,
        ref,
        g,
        n_steps=STEPS,
        backend="mujoco",
        plant=sim.plant_params(model, (B,), **kwargs),
    ).metrics
    m = sim.simulate(
        model,
        ref,
        g32,
        n_steps=STEPS,
        backend=backend,
        plant=sim.plant_params(model, (B,), **kwargs, dtype=np.float32),
    ).metrics
    nominal = sim.simulate(model, ref, g, n_steps=STEPS, backend="mujoco").metrics
    assert np.all(np.abs(c["rmse"] / nominal["rmse"] - 1) > 0.1)  # the plants matter
    for name in ("rmse", "effort", "max_abs_error", "effort_feedforward"):
        np.testing.assert_allclose(
            np.asarray(m[name]), c[name], rtol=1e-3, err_msg=name
        )


def test_a_payload_the_controller_does_not_know_is_held_by_k_e_plus_u(pouring):
    """0.5 kg at the hand in the plant only, a fixed posture, 30 s for the loop to settle (C,
    float64): the controller's torque K e + u balances the missing gravity torque J^T m g on every
    joint (to 1e-6 of the largest), and u sits at Eq. 26's fixed point alpha eps = exp(-|eps|) u
    (to 1e-9 N m)."""
    model, ref, gains = pouring
    posture = np.asarray(ref.x0, float)
    g = adaptation.make(model.nu, **gains, batch_shape=(1,), xp=np)
    mass = 0.5
    run = sim.simulate(
        model,
        posture,
        g,
        n_steps=60_000,
        backend="mujoco",
        plant=sim.plant_params(model, (1,), payload_mass=mass),
        trace_every=1000,
    )
    last = {k: v[0, -1] for k, v in run.traces.items()}
    assert np.abs(last["q_dot"]).max() < 1e-6  # settled
    data = mujoco.MjData(model)
    data.qpos[:] = last["q"]
    mujoco.mj_forward(model, data)
    body = int(model.site_bodyid[robots.end_effector_site(model)])
    jac = np.zeros((3, model.nv))
    mujoco.mj_jacBodyCom(model, data, jac, None, body)
    missing = jac.T @ (mass * -model.opt.gravity)
    e = posture - last["q"]
    held = last["k"] * e + last["u"]
    np.testing.assert_allclose(held, missing, atol=1e-6 * np.abs(missing).max())
    eps = g.pi[0] * (e + g.delta[0] * (0.0 - last["q_dot"]))
    np.testing.assert_allclose(
        g.alpha[0] * eps, np.exp(-np.abs(eps)) * last["u"], atol=1e-9
    )


def test_gradient_with_a_perturbed_plant_matches_finite_differences():
    """jax.grad w.r.t. beta and alpha through MJX with a heavier, more damped, rubbing plant, in
    float64, against central differences along a random direction (1e-5 relative)."""
    task = tasks.get("pouring")
    with jax.enable_x64(True):
        model = bioimp.robots.load("baxter_left")  # a fresh model: a float64 plant
        ref = jax.tree_util.tree_map(
            lambda a: jnp.asarray(a, jnp.float64), task.reference()
        )
        base = adaptation.make(
            model.nu,
            **{**task.gains, "beta": np.multiply(task.gains["beta"], 10.0)},
            dtype=jnp.float64,
        )
        plant = sim.plant_params(
            model,
            mass_scale=1.2,
            damping=1.0,
            friction=0.2,
            payload_mass=0.5,
            dtype=jnp.float64,
        )
        rng = np.random.default_rng(3)
        d_alpha = jnp.asarray(rng.normal(size=model.nu) * 0.05 * np.asarray(base.alpha))
        d_beta = jnp.asarray(rng.normal(size=model.nu) * 0.05 * np.asarray(base.beta))

        def loss(t):
            g = dataclasses.replace(
                base, alpha=base.alpha + t * d_alpha, beta=base.beta + t * d_beta
            )
            m = sim.simulate(
                model, ref, g, n_steps=150, backend="mjx", plant=plant
            ).metrics
            return m["rmse"] + 1e-3 * m["effort"]

        grad = float(jax.grad(loss)(0.0))
        h = 1e-4
        fd = (float(loss(h)) - float(loss(-h))) / (2 * h)
    assert grad != 0.0
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"mass_scale": 0.0}, "mass_scale: must be finite and > 0"),
        ({"damping": -1.0}, "damping: must be finite and >= 0"),
        ({"friction": np.ones(3)}, "friction: expected a shape among"),
        ({"payload_mass": np.nan}, "payload_mass: must be finite"),
        ({"com_offset": [0.0, np.inf, 0.0]}, "com_offset: must be finite, got inf"),
        ({"com_offset": 0.01}, r"com_offset: expected \(3,\) or batch"),
    ],
)
def test_bad_plant_values_are_named(pouring, kwargs, message):
    model, _, _ = pouring
    with pytest.raises(BioimpError, match=message):
        sim.plant_params(model, (B,), **kwargs)


def test_a_shape_that_is_both_the_batch_and_one_per_body_or_joint_is_refused(pouring):
    """A batch of 10 configurations on the 10-body arm (or 7 on its 7 joints): a (10,) mass
    scale could be either, so it is refused; batch + (1,) is one value per configuration."""
    model, _, _ = pouring
    with pytest.raises(
        BioimpError, match=r"mass_scale: shape \(10,\) is both the batch"
    ):
        sim.plant_params(
            model, (model.nbody,), mass_scale=np.linspace(1, 2, model.nbody)
        )
    with pytest.raises(
        BioimpError, match=r"damping: shape \(7,\) is both.*give \(7, 1\)"
    ):
        sim.plant_params(model, (model.nv,), damping=np.linspace(0, 1, model.nv))
    scales = np.linspace(1, 2, model.nbody)
    plant = sim.plant_params(model, (model.nbody,), mass_scale=scales[:, None])
    np.testing.assert_allclose(
        plant.body_mass, scales[:, None] * np.asarray(model.body_mass)[None]
    )
    damping = np.linspace(0, 1, model.nv)
    plant = sim.plant_params(model, (model.nv,), damping=damping[:, None])
    np.testing.assert_allclose(
        plant.dof_damping, np.repeat(damping[:, None], model.nv, 1)
    )
    # per body on another batch is unambiguous; so is an (x, y, z) offset on a batch of 3
    plant = sim.plant_params(model, (2,), mass_scale=scales)
    np.testing.assert_allclose(plant.body_mass[1], scales * np.asarray(model.body_mass))
    plant = sim.plant_params(model, (3,), com_offset=[0.0, 0.0, 0.01])
    assert plant.body_ipos.shape == (3, model.nbody, 3)
    with pytest.raises(BioimpError, match="com_offset: expected a shape among"):
        sim.plant_params(model, (3,), com_offset=np.zeros((3, 1)))


def test_a_plant_of_another_batch_is_refused(pouring):
    model, ref, gains = pouring
    g = adaptation.make(model.nu, **gains, batch_shape=(B,), xp=np)
    with pytest.raises(BioimpError, match=r"plant.body_mass: expected \(4, 10\)"):
        sim.simulate(
            model,
            ref,
            g,
            n_steps=10,
            backend="mujoco",
            plant=sim.plant_params(model, (2,)),
        )


def test_reproduce_with_a_mismatch_writes_its_figure_and_records_it(tmp_path, capsys):
    """`bioimp reproduce pouring --mismatch ...` on the C backend: the files, the mismatch in
    metrics.json, and heavier links than compensated make the shoulder work harder."""
    import json

    from bioimp import cli

    out = tmp_path / "m"
    argv = ["reproduce", "pouring", "--out", str(out), "--backend", "mujoco"]
    assert cli.main(argv + ["--mismatch", "mass_scale=1.2,payload_mass=0.5"]) == 0
    meta = json.loads((out / "metrics.json").read_text())
    assert meta["plant_mismatch"] == {"mass_scale": 1.2, "payload_mass": 0.5}
    assert (out / "figure.png").stat().st_size > 0
    assert (
        cli.main(
            [
                "reproduce",
                "pouring",
                "--out",
                str(tmp_path / "n"),
                "--backend",
                "mujoco",
            ]
        )
        == 0
    )
    nominal = json.loads((tmp_path / "n" / "metrics.json").read_text())
    assert meta["metrics"]["effort"] > 10 * nominal["metrics"]["effort"]
    assert nominal["plant_mismatch"] is None
    # the task file and robot model the run read are recorded by SHA-256, as a sweep's are
    assert set(meta["inputs"]) >= {"robot", "robot model"}
    assert all(len(f["sha256"]) == 64 for f in meta["inputs"].values())
    capsys.readouterr()
    for bad, message in (
        ("mass=1.2", "is not KEY=VALUE with KEY one of"),
        ("mass_scale=heavy", "mass_scale: 'heavy' is not a number"),
        ("mass_scale=1_0", "mass_scale: '1_0' is not a number"),
        ("mass_scale=0", "mismatch: mass_scale: must be finite and > 0"),
        ("payload_mass=nan", "mismatch: payload_mass: must be finite"),
    ):
        assert cli.main(argv[:3] + [str(tmp_path / "bad"), "--mismatch", bad]) == 2
        out_err = capsys.readouterr()
        assert (
            message in out_err.err and "differs from the compensated" not in out_err.out
        )
    assert not (tmp_path / "bad").exists() or not any((tmp_path / "bad").iterdir())
    with pytest.raises(BioimpError, match="mismatch: unknown foo; allowed: mass_scale"):
        bioimp.reproduce.run(bioimp.tasks.get("pouring"), mismatch={"foo": 1.0})


def _mjx_gravity(mx, d):
    """MJX's own gravity torque: its RNE at the pose with zero velocity."""
    from mujoco import mjx

    still = mjx.com_vel(mx, d.replace(qvel=jnp.zeros_like(d.qvel)))
    return mjx.rne(mx, still).qfrc_bias


@pytest.mark.parametrize("compensation", ["bias", "gravity"])
def test_the_nominal_compensation_in_the_plants_frame_is_the_nominal_models_own(
    compensation,
):
    """The compensation MJX computes under a plant (the nominal composite inertias in the
    plant's frame, its motion dofs reused) against the nominal model's own full pass (centres of
    mass, velocities, bias force) at the same random states, with masses and inertias off by up
    to 30 %, a payload and the hand's centre of mass moved: equal to float32 rounding (1e-5 of
    the largest torque)."""
    from mujoco import mjx

    from bioimp.sim import mjx_backend

    model = robots.load("baxter_left")
    rng = np.random.default_rng(3)
    prepared = mjx_backend.Plant(model)
    mx, model = prepared.mx, prepared.model
    plant = sim.plant_params(
        model,
        (),
        mass_scale=rng.uniform(0.7, 1.3, model.nbody),
        payload_mass=0.8,
        com_offset=[0.03, -0.02, 0.05],
        dtype=np.float32,
    )
    mx_plant, _ = mjx_backend.plant_model(prepared, plant)
    # compiled once, not run op by op: MJX's passes dispatched eagerly take seconds a state
    passes = jax.jit(lambda m, d: mjx.fwd_velocity(m, mjx.fwd_position(m, d)))
    compensate = jax.jit(
        lambda d: mjx_backend._nominal_compensation(mx, d, compensation)
    )
    for _ in range(3):
        d = mjx.make_data(model).replace(
            qpos=jnp.asarray(rng.uniform(-1, 1, model.nq), jnp.float32),
            qvel=jnp.asarray(rng.uniform(-2, 2, model.nv), jnp.float32),
        )
        nominal = passes(mx, d)  # its own whole pass
        d = passes(mx_plant, d)
        got = compensate(d)
        if compensation == "bias":
            want = nominal.qfrc_bias
        else:
            want = jax.jit(_mjx_gravity)(mx, nominal)
        plant_own = d.qfrc_bias
        scale = float(jnp.max(jnp.abs(want)))
        assert (
            float(jnp.max(jnp.abs(plant_own - want))) > 1e-2 * scale
        )  # the plant differs
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-5 * scale)


BRANCHED = """
<mujoco>
  <worldbody>
    <body name="a" pos="0 0 1">
      <joint type="hinge" axis="0 1 0"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.04" mass="1.5"/>
      <body name="b" pos="0.3 0 0">
        <joint type="hinge" axis="1 0 0"/>
        <geom type="box" size="0.05 0.1 0.02" pos="0.05 0.02 0" mass="0.7"/>
      </body>
      <body name="c" pos="0.15 0 0" euler="30 0 45">
        <joint type="hinge" axis="0 0 1"/>
        <joint type="hinge" axis="0 1 0"/>
        <geom type="capsule" fromto="0 0 0 0 0.25 0.1" size="0.03" mass="0.9"/>
      </body>
    </body>
    <body name="d" pos="1 0 0.5">
      <joint type="hinge" axis="1 1 0"/>
      <geom type="box" size="0.1 0.05 0.03" pos="0 0.1 0" mass="2.0"/>
    </body>
  </worldbody>
</mujoco>
"""


@pytest.mark.parametrize(
    "compensation, gravity", [("bias", True), ("gravity", True), ("bias", False)]
)
def test_the_compensations_tree_sums_hold_on_a_branched_model_with_two_trees(
    compensation, gravity
):
    """`_bias_force` sums RNE's tree passes as products; on a model with a branch, a body with
    two joints and a second tree it equals MJX's own RNE (float64), also with the model's
    gravity switched off."""
    from mujoco import mjx

    from bioimp.sim import mjx_backend

    model = mujoco.MjModel.from_xml_string(BRANCHED)
    if not gravity:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_GRAVITY
    rng = np.random.default_rng(5)
    with jax.enable_x64(True):
        mx = mjx.put_model(model)

        @jax.jit
        def both(qpos, qvel):  # the compensation and MJX's own, at one state
            d = mjx.make_data(mx).replace(qpos=qpos, qvel=qvel)
            d = mjx.fwd_velocity(mx, mjx.fwd_position(mx, d))
            want = d.qfrc_bias if compensation == "bias" else _mjx_gravity(mx, d)
            return mjx_backend._nominal_compensation(mx, d, compensation), want

        for _ in range(3):
            got, want = both(
                jnp.asarray(rng.uniform(-1, 1, model.nq)),
                jnp.asarray(rng.uniform(-2, 2, model.nv)),
            )
            assert float(jnp.max(jnp.abs(want))) > 1e-3
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), atol=1e-10)


def test_the_mass_matrix_from_tree_sums_equals_mjx_and_mujoco():
    """`_mass_matrix` builds qM from the bodies' own inertias with `_tree_sums` where MJX's
    `crb` scans the tree: on the branched model with two trees, a body with two joints and
    armature added, it equals MJX's qM (float64) and MuJoCo's `mj_fullM` at random poses."""
    from mujoco import mjx

    from bioimp.sim import mjx_backend

    model = mujoco.MjModel.from_xml_string(BRANCHED)
    model.dof_armature[:] = np.linspace(0.01, 0.05, model.nv)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(7)
    with jax.enable_x64(True):
        mx = mjx.put_model(model)

        @jax.jit
        def both(qpos):
            d = mjx.fwd_position(mx, mjx.make_data(mx).replace(qpos=qpos))
            return mjx_backend._mass_matrix(mx, d), mjx.full_m(mx, d)

        for _ in range(3):
            qpos = rng.uniform(-1, 1, model.nq)
            got, want = (np.asarray(a) for a in both(jnp.asarray(qpos)))
            data.qpos[:] = qpos
            mujoco.mj_forward(model, data)
            dense = np.zeros((model.nv, model.nv))
            mujoco.mj_fullM(model, data, dense)
            assert np.count_nonzero(np.abs(want) > 1e-9) > model.nv  # coupled dofs
            np.testing.assert_allclose(got, want, atol=1e-10)
            np.testing.assert_allclose(got, dense, atol=1e-10)


@pytest.mark.parametrize(
    "name, message",
    [
        ("model.com_offset", "model.com_offset takes one axis"),
        ("model.com_offset.w", "model.com_offset takes one axis"),
        ("model.payload_mass.W2", "model.payload_mass takes no qualifier"),
        ("model.mass_scale.moon", "unknown body 'moon'"),
        ("model.damping.X9", "X9"),
        ("model.stiffness", "unknown plant parameter"),
    ],
)
def test_bad_plant_parameter_names_are_refused(pouring, name, message):
    from bioimp import params

    model, _, _ = pouring
    with pytest.raises(BioimpError, match=message):
        params.parse(name, robots.joint_names(model), "axes", robots.body_names(model))


def test_plant_inputs_place_each_parameter(pouring):
    """Named plant parameters to `sim.plant_params` arguments: a body's mass scale, one joint's
    damping, one axis of the hand's centre-of-mass offset, the payload."""
    from bioimp import params

    model, _, _ = pouring
    joints, bodies = robots.joint_names(model), robots.body_names(model)
    names = ("model.mass_scale.left_hand", "model.damping.W2", "model.com_offset.z")
    names += ("model.payload_mass",)
    ps = [params.parse(n, joints, "axes", bodies) for n in names]
    values = {n: np.array([1.5, 2.0]) for n in names}
    kwargs = params.plant_inputs(ps, values, model)
    hand = list(bodies).index("left_hand")
    assert kwargs["mass_scale"][:, hand].tolist() == [1.5, 2.0]
    assert np.sum(kwargs["mass_scale"] != 1.0) == 2
    np.testing.assert_array_equal(kwargs["damping"][:, -1], [1.5, 2.0])
    np.testing.assert_array_equal(
        kwargs["damping"][:, :-1], np.tile(model.dof_damping[:-1], (2, 1))
    )
    np.testing.assert_array_equal(kwargs["com_offset"], [[0, 0, 1.5], [0, 0, 2.0]])
    plant = sim.plant_params(model, (2,), **kwargs)
    site_body = int(model.site_bodyid[robots.end_effector_site(model)])
    moved = plant.body_ipos - model.body_ipos
    np.testing.assert_allclose(moved[:, site_body], [[0, 0, 1.5], [0, 0, 2.0]])
    assert np.count_nonzero(moved) == 2
