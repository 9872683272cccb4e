"""The serial-chain physics (`bioimp.sim._chain`) against the MuJoCo C engine, in float64.

Two models: the built-in Baxter arm (world-welded mount, welded hand carrying the site, axes
along z) and a 3-joint user arm (joint anchors off the body origins, tilted axes and frames, a
welded bracket between two links, full inertia tensors, a ``ref`` that moves ``qpos0``, tilted
gravity, armature and damping on every joint).
"""

import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from bioimp import robots
from bioimp.errors import BioimpError
from bioimp.sim import _chain, _plant
from bioimp.sim._model import physics_model

# float64 results of the same quantities computed by two programs that sum in different orders:
# the errors are ~1e-15 (a few roundings of values of order one); 1e-9 leaves room for the
# growth of rounding differences over 10,000 steps of a chaotic arm (seen: ~1e-12)
REL_TOL = 1e-9
# gradients against central differences with step FD_STEP: truncation O(step^2) ~1e-10 and
# rounding ~1e-12 / step relative, both well under this (seen: ~1e-9)
GRAD_TOL = 1e-6
FD_STEP = 1e-5
# steps of the differentiated rollout: each step's derivative is what is checked
GRAD_STEPS = 2
# a float32 step against MuJoCo's float64 one: a few thousand roundings of values of order one
# and a solve with the mass matrix (its error relative to the step's velocity); seen: <= 10
# eps32 in qvel, 0.5 eps32 in qpos; 100 eps32 leaves a ten-fold margin for other hosts' rounding
F32_TOL = 100 * float(np.finfo(np.float32).eps)
N_STATES = 50
N_STEPS = 10_000

THREE_LINK = """
<mujoco model="three_link">
  <compiler angle="radian"/>
  <option timestep="0.0005" integrator="{integrator}" gravity="0.4 -0.3 -9.81">
    {flag}
  </option>
  <worldbody>
    <body name="base" pos="0.1 -0.2 0.5" quat="0.9 0.1 0.3 0.2">
      <joint name="j1" axis="0.2 0.3 1" pos="0.02 -0.01 0.03" damping="0.5" armature="0.02"
             ref="0.3" {j1}/>
      <inertial pos="0.05 0.01 0.1" mass="2.0"
                fullinertia="0.03 0.02 0.025 0.004 -0.003 0.002"/>
      {geom1}
      <body name="link2" pos="0.1 0.05 0.3" quat="0.7 0.7 0.1 0">
        <joint name="j2" type="{j2type}" axis="1 0.1 0" pos="-0.03 0.02 0.01" damping="0.3"
               armature="0.01" {j2}/>
        {extra_joint}
        <inertial pos="0.02 0.03 0.15" mass="1.5"
                  fullinertia="0.02 0.018 0.006 -0.002 0.001 0.003"/>
        <body name="bracket" pos="0.05 0 0.25" quat="0.8 0 0.6 0">
          <inertial pos="0.01 0.0 0.02" mass="0.3" diaginertia="0.001 0.0008 0.0005"/>
          <body name="link3" pos="0 0.1 0.1" quat="0.6 0 0 0.8">
            <joint name="j3" axis="0 1 0.3" pos="0.01 0.01 -0.02" damping="0.2"
                   armature="0.005" {j3}/>
            <inertial pos="0.03 -0.01 0.12" mass="0.8"
                      fullinertia="0.006 0.007 0.002 0.0005 -0.0004 0.0003"/>
            {geom3}
            <site name="end_effector" pos="0.05 0.02 0.2" quat="0.9 0.3 0.1 0.3"/>
          </body>
        </body>
        {branch}
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="j1" ctrlrange="-20 20" ctrllimited="true" {motor1}/>
    <motor joint="{j2motor}" ctrlrange="-15 15" ctrllimited="true"/>
    <motor joint="j3" ctrlrange="-10 10" ctrllimited="true"/>
  </actuator>
</mujoco>
"""
THREE_LINK_DEFAULTS = dict(
    integrator="Euler",
    flag='<flag contact="disable"/>',
    j1="",
    j2="",
    j3="",
    j2type="hinge",
    j2motor="j2",
    extra_joint="",
    branch="",
    geom1="",
    geom3="",
    motor1="",
)


def three_link(**changes):
    return mujoco.MjModel.from_xml_string(
        THREE_LINK.format(**{**THREE_LINK_DEFAULTS, **changes})
    )


@pytest.fixture(scope="module")
def x64():
    with jax.enable_x64(True):
        yield


@pytest.fixture(scope="module", params=["baxter", "three_link"])
def arm(request, x64):
    if request.param == "baxter":
        model = physics_model(robots.load("baxter_left"), "off")
    else:
        model = three_link()
    return model, _chain.from_model(model)


def _evaluate(chain, params, q, qvel, wrench):
    """Per state: site position, bias, gravity-only bias, mass matrix, wrench force, ee com."""
    kin = _chain.kinematics(chain, q)
    return (
        kin.site_xpos,
        _chain.bias_force(chain, params, kin, qvel),
        _chain.bias_force(chain, params, kin, qvel, velocity=False),
        _chain.mass_matrix(chain, params, kin),
        _chain.wrench_force(chain, params, kin, wrench),
        _chain.body_com(chain, params, kin, chain.ee_body),
    )


def _mujoco_evaluate(model, chain, q, qvel, wrench):
    d, d0 = mujoco.MjData(model), mujoco.MjData(model)
    out = []
    for qi, vi, wi in zip(q, qvel, wrench, strict=True):
        d.qpos[:], d.qvel[:] = qi, vi
        mujoco.mj_forward(model, d)
        d0.qpos[:] = qi
        mujoco.mj_forward(model, d0)
        full = np.zeros((model.nv, model.nv))
        mujoco.mj_fullM(model, d, full)
        ft = np.zeros(model.nv)
        body = chain.ee_body
        mujoco.mj_applyFT(model, d, wi[:3], wi[3:], d.xipos[body], body, ft)
        out.append(
            (
                d.site_xpos[chain.ee_site].copy(),
                d.qfrc_bias.copy(),
                d0.qfrc_bias.copy(),
                full,
                ft,
                d.xipos[body].copy(),
            )
        )
    return [np.stack(x) for x in zip(*out, strict=True)]


def _states(model, rng, n=N_STATES):
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    unlimited = ~(hi > lo)
    lo = np.where(unlimited, -np.pi, lo)
    hi = np.where(unlimited, np.pi, hi)
    q = rng.uniform(lo, hi, (n, model.nv))
    qvel = rng.normal(0.0, 2.0, (n, model.nv))
    wrench = rng.normal(0.0, 10.0, (n, 6))
    return q, qvel, wrench


def _rel(a, b):
    """Per state, the relative error of ``a`` against ``b`` (norms over the trailing axes)."""
    a, b = np.asarray(a), np.asarray(b)
    axes = tuple(range(1, b.ndim))
    return np.linalg.norm(a - b, axis=axes) / np.linalg.norm(b, axis=axes)


def _check_states(model, chain, params, rng):
    q, qvel, wrench = _states(model, rng)
    ours = jax.vmap(lambda *a: _evaluate(chain, params, *a))(q, qvel, wrench)
    theirs = _mujoco_evaluate(model, chain, q, qvel, wrench)
    names = ("site_xpos", "qfrc_bias", "gravity bias", "qM", "mj_applyFT", "xipos")
    for name, a, b in zip(names, ours, theirs, strict=True):
        err = _rel(a, b).max()
        assert err <= REL_TOL, f"{name}: relative error {err:.3g}"


def test_states_against_mujoco(arm):
    model, chain = arm
    _check_states(
        model,
        chain,
        _chain.nominal_params(chain, jnp.float64),
        np.random.default_rng(0),
    )


def _perturbed(model, rng):
    """A PlantParams of other masses, inertias, centres of mass, damping and armature, and the
    MjModel with the same values written in."""
    plant = _plant.plant_params(
        model,
        mass_scale=rng.uniform(0.7, 1.4, model.nbody),
        damping=rng.uniform(0.0, 2.0, model.nv),
        armature=rng.uniform(0.005, 0.05, model.nv),
        payload_mass=0.4,
        com_offset=(0.01, -0.02, 0.03),
    )
    other = copy.deepcopy(model)
    for field in _plant.FIELDS[:-1]:
        getattr(other, field)[:] = np.asarray(getattr(plant, field))
    return plant, other


def test_per_parameter_plant_against_mujoco(arm):
    model, chain = arm
    rng = np.random.default_rng(1)
    plant, other = _perturbed(model, rng)
    assert not np.allclose(other.body_ipos, model.body_ipos)
    _check_states(other, chain, _chain.params_of(plant), rng)


@pytest.fixture(scope="module")
def rollout(x64):
    """Jitted ``lax.scan`` of `_chain.step` per chain: (params, q0, qvel0, ctrl (n, nv),
    wrench (n, 6)) -> (qpos, qvel) each (n, nv)."""
    cache = {}

    def get(chain):
        if chain not in cache:

            def run(params, q0, qvel0, ctrl, wrench):
                def body(carry, x):
                    q, qvel = _chain.step(chain, params, *carry, x[0], wrench=x[1])
                    return (q, qvel), (q, qvel)

                return jax.lax.scan(body, (q0, qvel0), (ctrl, wrench))[1]

            cache[chain] = jax.jit(run)
        return cache[chain]

    return get


def _smooth_inputs(model, rng, n):
    """Random smooth torques (sums of sines within the motors' range) and wrenches."""
    t = np.arange(n)[:, None, None] * model.opt.timestep
    freq = rng.uniform(0.2, 2.0, (1, 3, model.nv))
    phase = rng.uniform(0.0, 2 * np.pi, (1, 3, model.nv))
    amp = 0.3 * np.abs(model.actuator_ctrlrange[:, 1])[None, None] / 3
    ctrl = (amp * np.sin(2 * np.pi * freq * t + phase)).sum(1)
    freq_w = rng.uniform(0.2, 1.0, (1, 6))
    wrench = 5.0 * np.sin(2 * np.pi * freq_w * t[:, :, 0] + rng.uniform(0, 6, (1, 6)))
    return ctrl, wrench


def _mujoco_rollout(model, body, q0, ctrl, wrench):
    d = mujoco.MjData(model)
    d.qpos[:] = q0
    qpos, qvel = np.zeros_like(ctrl), np.zeros_like(ctrl)
    for k in range(len(ctrl)):
        d.ctrl[:] = ctrl[k]
        d.xfrc_applied[body] = wrench[k]
        mujoco.mj_step(model, d)
        qpos[k], qvel[k] = d.qpos, d.qvel
    return qpos, qvel


def _trajectory_error(a, b):
    return np.abs(np.asarray(a) - b).max() / np.abs(b).max()


@pytest.mark.parametrize("plant", ["nominal", "perturbed"])
def test_trajectories_against_mujoco(arm, rollout, plant):
    model, chain = arm
    rng = np.random.default_rng(2)
    params = _chain.nominal_params(chain, jnp.float64)
    if plant == "perturbed":
        plant_params, model = _perturbed(model, rng)
        params = _chain.params_of(plant_params)
    ctrl, wrench = _smooth_inputs(model, rng, N_STEPS)
    q0 = model.qpos0 + rng.uniform(-0.3, 0.3, model.nv)
    qpos, qvel = rollout(chain)(params, q0, np.zeros(model.nv), ctrl, wrench)
    ref_qpos, ref_qvel = _mujoco_rollout(model, chain.ee_body, q0, ctrl, wrench)
    assert np.abs(ref_qvel).max() > 1.0  # the arm moves
    assert _trajectory_error(qpos, ref_qpos) <= REL_TOL
    assert _trajectory_error(qvel, ref_qvel) <= REL_TOL


def _one_step(model, chain, dtype, rng):
    """One step from random states with controls beyond the motors' ranges, an applied joint
    force and a wrench: ours (vmapped over the states, in ``dtype``) and mj_step's."""
    q, qvel, wrench = _states(model, rng)
    ctrl = (
        2.0 * rng.uniform(-1, 1, (N_STATES, model.nv)) * model.actuator_ctrlrange[:, 1]
    )
    applied = rng.normal(0.0, 3.0, (N_STATES, model.nv))
    params = _chain.nominal_params(chain, dtype)
    step = lambda *a: _chain.step(chain, params, *a[:3], qfrc_applied=a[3], wrench=a[4])
    ours = jax.vmap(step)(
        *(jnp.asarray(x, dtype) for x in (q, qvel, ctrl, applied, wrench))
    )
    d = mujoco.MjData(model)
    theirs = np.zeros((2, N_STATES, model.nv))
    for k in range(N_STATES):
        d.qpos[:], d.qvel[:], d.ctrl[:] = q[k], qvel[k], ctrl[k]
        d.qfrc_applied[:] = applied[k]
        d.xfrc_applied[chain.ee_body] = wrench[k]
        mujoco.mj_step(model, d)
        theirs[:, k] = d.qpos, d.qvel
    return ours, theirs


@pytest.mark.parametrize("variant", ["plain", "eulerdamp_off", "force_limited"])
def test_one_step_against_mj_step(x64, variant):
    """Controls beyond the motors' range are clamped as MuJoCo does (and their force where it
    is limited); with Euler damping disabled the damping is explicit."""
    eulerdamp = "disable" if variant == "eulerdamp_off" else "enable"
    motor1 = (
        'forcerange="-8 8" forcelimited="true"' if variant == "force_limited" else ""
    )
    model = three_link(
        flag=f'<flag contact="disable" eulerdamp="{eulerdamp}"/>', motor1=motor1
    )
    chain = _chain.from_model(model)
    assert chain.eulerdamp == (eulerdamp == "enable")
    assert (chain.force_range is None) == (variant != "force_limited")
    (qpos, qvel), (ref_qpos, ref_qvel) = _one_step(
        model, chain, jnp.float64, np.random.default_rng(3)
    )
    assert _rel(qpos, ref_qpos).max() <= REL_TOL
    assert _rel(qvel, ref_qvel).max() <= REL_TOL


REFUSALS = {
    "branch": (
        dict(
            branch='<body name="side"><inertial pos="0 0 0" mass="0.1" diaginertia="1e-4 1e-4 1e-4"/></body>'
        ),
        "body 'side' is a second child of 'link2'",
    ),
    "ball": (dict(j2type="ball", j2motor="j1"), "joint 'j2' is a ball joint"),
    "slide": (dict(j2type="slide"), "joint 'j2' is a slide joint"),
    "two_joints": (
        dict(extra_joint='<joint name="j2b" axis="0 0 1"/>'),
        "body 'link2' has 2 joints ['j2', 'j2b']",
    ),
    "stiffness": (dict(j2='stiffness="10"'), "joint 'j2' has stiffness 10"),
    "frictionloss": (dict(j3='frictionloss="0.1"'), "joint 'j3' has frictionloss 0.1"),
    "limited": (dict(j1='range="-1 1" limited="true"'), "joint 'j1' is limited"),
    "contacts": (
        dict(
            flag="",
            geom1='<geom name="g1" type="sphere" size="0.05"/>',
            geom3='<geom name="g3" type="sphere" size="0.05"/>',
        ),
        "geoms 'g1' (body 'base') and 'g3' (body 'link3') can collide",
    ),
    "rk4": (dict(integrator="RK4"), "integrator mjINT_RK4"),
    "damper": (
        dict(flag='<flag contact="disable" damper="disable"/>'),
        '<flag damper="disable"/>',
    ),
    "implicitfast": (dict(integrator="implicitfast"), "integrator mjINT_IMPLICITFAST"),
}


@pytest.mark.parametrize("case", sorted(REFUSALS))
def test_refusals_name_the_body_joint_or_field(case):
    changes, message = REFUSALS[case]
    model = three_link(**changes)
    with pytest.raises(BioimpError, match="backend 'chain'") as err:
        _chain.from_model(model)
    assert message in str(err.value)


def test_contacts_on_without_colliding_geoms_and_the_limited_builtin():
    """Contacts enabled with no geom able to collide is exact (accepted); the built-in arm as
    loaded has joint limits (refused, naming the first joint), without them it is a chain."""
    _chain.from_model(three_link(flag=""))
    with pytest.raises(BioimpError, match="joint 'S0' is limited"):
        _chain.from_model(robots.load("baxter_left"))
    chain = _chain.from_model(physics_model(robots.load("baxter_left"), "off"))
    assert (chain.nv, chain.nbody, chain.ee_body) == (7, 10, 9)
    assert chain.body_dof == (-1, -1, 0, 1, 2, 3, 4, 5, 6, -1)


def test_chain_is_hashable_by_content(x64):
    a, b = _chain.from_model(three_link()), _chain.from_model(three_link())
    assert a == b and hash(a) == hash(b)
    assert a != _chain.from_model(
        three_link(flag='<flag contact="disable" gravity="disable"/>')
    )


def test_gradients_against_central_differences(x64):
    """jax.grad w.r.t. the controls and jax.jvp w.r.t. every plant parameter (masses,
    inertias, centres of mass, damping, armature along one random direction) of a short
    rollout, run eagerly (compiling a reverse-mode rollout takes XLA:CPU tens of seconds)."""
    model = three_link()
    chain = _chain.from_model(model)
    rng = np.random.default_rng(4)
    ctrl, wrench = _smooth_inputs(model, rng, GRAD_STEPS)
    q0 = model.qpos0 + rng.uniform(-0.3, 0.3, 3)
    qvel0 = rng.normal(0.0, 2.0, 3)
    weights = rng.normal(size=3)
    h = model.opt.timestep

    def loss(ctrl, params):
        q, qvel = jnp.asarray(q0), jnp.asarray(qvel0)
        for k in range(GRAD_STEPS):
            q, qvel = _chain.step(chain, params, q, qvel, ctrl[k], wrench=wrench[k])
        # the changes over the rollout, scaled by 1 / h so that the velocity's is of order one
        return jnp.sum(weights * (qvel - qvel0 + q - q0)) / h

    params = _chain.nominal_params(chain, jnp.float64)
    grad = jax.grad(loss)(jnp.asarray(ctrl), params)
    direction = rng.normal(size=ctrl.shape)
    step = FD_STEP * direction
    fd = (loss(ctrl + step, params) - loss(ctrl - step, params)) / (2 * FD_STEP)
    analytic = np.sum(np.asarray(grad) * direction)
    assert abs(analytic - fd) <= GRAD_TOL * abs(fd)

    # a direction scaled to each field's size (the world body's entries stay unused)
    tangent = jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape)) * x, params)
    _, jvp = jax.jvp(lambda p: loss(ctrl, p), (params,), (tangent,))
    shifted = [
        jax.tree.map(lambda x, t, s=sign: x + s * FD_STEP * t, params, tangent)
        for sign in (1.0, -1.0)
    ]
    fd = (loss(ctrl, shifted[0]) - loss(ctrl, shifted[1])) / (2 * FD_STEP)
    assert abs(jvp - fd) <= GRAD_TOL * abs(fd)


def test_float32_step_agrees_with_mujoco(arm):
    """A float32 step (inputs, parameters and result float32) against MuJoCo's float64 one."""
    model, chain = arm
    (qpos, qvel), (ref_qpos, ref_qvel) = _one_step(
        model, chain, jnp.float32, np.random.default_rng(5)
    )
    assert qpos.dtype == qvel.dtype == jnp.float32
    assert _rel(qvel, ref_qvel).max() <= F32_TOL
    assert _rel(qpos, ref_qpos).max() <= F32_TOL


def test_step_is_elementwise_arithmetic(arm):
    """The vmapped step lowers to elementwise arithmetic: no matrix products, gathers or
    scatters, each of which would be a kernel of its own (lowered, not compiled: cheap)."""
    model, chain = arm
    params = _chain.nominal_params(chain, jnp.float32)
    batch = jnp.zeros((4, model.nv), jnp.float32)

    def step(q, qvel, ctrl):
        return _chain.step(
            chain, params, q, qvel, ctrl, wrench=jnp.ones(6, jnp.float32)
        )

    text = jax.jit(jax.vmap(step)).lower(batch, batch, batch).as_text()
    for op in ("dot_general", "gather", "scatter", "while", "custom_call"):
        assert f"stablehlo.{op}" not in text, op


def test_step_with_the_callers_kinematics(x64):
    """`step` given the kinematics the caller computed at q steps as it does without."""
    model = three_link()
    chain = _chain.from_model(model)
    params = _chain.nominal_params(chain, jnp.float64)
    q, qvel, wrench = _states(model, np.random.default_rng(7), n=4)
    ctrl = np.ones((4, 3))

    def both(q, qvel, ctrl, wrench):
        kin = _chain.kinematics(chain, q)
        given = _chain.step(chain, params, q, qvel, ctrl, wrench=wrench, kin=kin)
        return given, _chain.step(chain, params, q, qvel, ctrl, wrench=wrench)

    given, own = jax.vmap(both)(q, qvel, ctrl, wrench)
    for a, b in zip(given, own, strict=True):
        np.testing.assert_allclose(a, b, rtol=REL_TOL)
