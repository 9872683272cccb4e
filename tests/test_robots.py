"""The Baxter left-arm MJCF against the reference numbers read from Rethink's URDF.

Reference values: ../shared/baxter/README.md (URDF loaded in MuJoCo 4.0.1, left arm, torso fixed).
"""

import subprocess
import sys

import jax
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from bioimp import robots
from bioimp.errors import BioimpError

from .conftest import NEUTRAL

ARM_MASS = 19.711  # kg, README 1b (sum of the eight link masses)
END_POINT_ZERO = np.array([0.815, 1.010, 0.321])  # m, README 1c, q = 0
END_POINT_NEUTRAL = np.array([0.636, 0.831, 0.195])  # m, README 1c, neutral pose
GRAVITY_NEUTRAL = np.array(
    [0.0, -47.59, 0.03, -13.54, 0.20, -0.07, 0.00]
)  # N m, README 1c
DIAG_M_ZERO = np.array(
    [3.92, 3.09, 0.064, 0.628, 0.0089, 0.027, 0.0006]
)  # kg m^2, README 1c
# The reference positions are given to 1 mm and the torques to 0.01 N m; the URDF's 1e-4 kg helper
# links, which the MJCF leaves out, move them by less than that.
POSITION_TOL = 1.5e-3  # m
TORQUE_TOL = 0.02  # N m
# diag M is printed to two significant figures.
DIAG_M_RTOL = 0.01
DIAG_M_ATOL = 5e-5


def _forward(model, qpos):
    data = mujoco.MjData(model)
    data.qpos[:] = qpos
    mujoco.mj_forward(model, data)
    return data


def test_shape_and_names(baxter):
    assert (baxter.nq, baxter.nv, baxter.nu) == (7, 7, 7)
    assert robots.joint_names(baxter) == ["S0", "S1", "E0", "E1", "W0", "W1", "W2"]
    assert baxter.opt.timestep == pytest.approx(0.0005)
    assert baxter.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_CONTACT


def test_arm_mass(baxter):
    assert baxter.body_mass.sum() == pytest.approx(ARM_MASS, abs=1e-3)


@pytest.mark.parametrize(
    "qpos, expected", [(np.zeros(7), END_POINT_ZERO), (NEUTRAL, END_POINT_NEUTRAL)]
)
def test_end_point(baxter, qpos, expected):
    site = robots.end_effector_site(baxter)
    np.testing.assert_allclose(
        _forward(baxter, qpos).site_xpos[site], expected, atol=POSITION_TOL
    )


def test_gravity_torque_at_neutral(baxter):
    data = _forward(baxter, NEUTRAL)  # qvel = 0, so qfrc_bias is gravity alone
    np.testing.assert_allclose(data.qfrc_bias, GRAVITY_NEUTRAL, atol=TORQUE_TOL)


def test_mass_matrix_diagonal_at_zero(baxter):
    data = _forward(baxter, np.zeros(7))
    full = np.zeros((7, 7))
    mujoco.mj_fullM(baxter, data, full)
    link_only = np.diag(full) - baxter.dof_armature  # the URDF has no armature
    np.testing.assert_allclose(
        link_only, DIAG_M_ZERO, rtol=DIAG_M_RTOL, atol=DIAG_M_ATOL
    )


def test_urdf_limits_and_damping(baxter):
    np.testing.assert_allclose(baxter.dof_damping, 0.7)
    np.testing.assert_allclose(
        robots.torque_limits(baxter)[:, 1], [50, 100, 50, 50, 15, 15, 15]
    )
    np.testing.assert_allclose(baxter.jnt_range[1], [-2.147, 1.047])
    assert (
        robots.torque_limits(robots.load("baxter_left", s1_effort=50.0))[1, 1] == 50.0
    )


def test_paper_gain_range_is_stable(baxter):
    """K = K_max = 200 N m/rad with D = 2 sqrt(K) on every joint (Eqs. 9, 14) at 2000 Hz.

    The W2 note in the Baxter README: without armature this diverges on the wrist.
    """
    stiffness = 200.0
    damping = 2.0 * np.sqrt(stiffness)
    data = _forward(baxter, NEUTRAL)
    data.qvel[:] = 0.5
    limits = robots.torque_limits(baxter)
    for _ in range(4000):
        tau = data.qfrc_bias + stiffness * (NEUTRAL - data.qpos) - damping * data.qvel
        data.ctrl[:] = np.clip(tau, limits[:, 0], limits[:, 1])
        mujoco.mj_step(baxter, data)
    assert np.all(np.isfinite(data.qpos))
    assert np.abs(data.qpos - NEUTRAL).max() < 1e-3
    assert np.abs(data.qvel).max() < 1e-2


def test_mjx_steps_without_nan(baxter):
    mx = mjx.put_model(baxter)
    dx = mjx.put_data(baxter, _forward(baxter, NEUTRAL))
    step = jax.jit(mjx.step)
    for _ in range(20):
        dx = step(mx, dx.replace(ctrl=dx.qfrc_bias))
    assert np.all(np.isfinite(np.asarray(dx.qpos)))
    np.testing.assert_allclose(np.asarray(dx.qpos), NEUTRAL, atol=1e-3)


def test_cli_acceptance_line():
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import bioimp; m = bioimp.robots.load('baxter_left'); print(m.nq, m.nu)",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == "7 7"


# ---- user models and their errors


def _write(tmp_path, body, actuators=""):
    path = tmp_path / "arm.xml"
    path.write_text(
        f"<mujoco><worldbody>{body}</worldbody><actuator>{actuators}</actuator></mujoco>"
    )
    return path


TWO_LINK = (
    '<body><joint name="a" type="hinge"/><geom size="0.05" mass="1"/>'
    '<body pos="0.3 0 0"><joint name="b" type="hinge"/><geom size="0.05" mass="1"/></body></body>'
)


def test_user_model_loads(tmp_path):
    path = _write(tmp_path, TWO_LINK, '<motor joint="a"/><motor joint="b"/>')
    model = robots.load(path)
    assert robots.joint_names(model) == ["a", "b"]


@pytest.mark.parametrize(
    "body, actuators, message",
    [
        ('<body><geom size="0.1"/></body>', "", "has no joints"),
        (TWO_LINK, "", "has no actuators"),
        (TWO_LINK, '<motor joint="a"/>', "2 joints but 1 actuators"),
        (TWO_LINK, '<motor joint="b"/><motor joint="a"/>', "must drive joint 0"),
        (
            TWO_LINK,
            '<motor joint="a" gear="2"/><motor joint="b"/>',
            "plain <motor> with gear 1",
        ),
        (TWO_LINK, '<position joint="a"/><motor joint="b"/>', "plain <motor>"),
        (
            '<body><joint name="j" type="slide"/><geom size="0.1"/></body>',
            '<motor joint="j"/>',
            "non-hinge",
        ),
    ],
)
def test_user_model_errors(tmp_path, body, actuators, message):
    path = _write(tmp_path, body, actuators)
    with pytest.raises(BioimpError, match=message):
        robots.load(path)


def test_unknown_robot_and_bad_file(tmp_path):
    with pytest.raises(BioimpError, match="neither a built-in robot"):
        robots.load("baxter_right_nonexistent")
    bad = tmp_path / "bad.xml"
    bad.write_text("<mujoco><worldbody><body>")
    with pytest.raises(BioimpError, match="could not be compiled"):
        robots.load(bad)
    with pytest.raises(BioimpError, match="s1_effort"):
        robots.load("baxter_left", s1_effort=-1.0)
