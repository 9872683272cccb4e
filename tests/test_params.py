"""Named parameters of a run (`bioimp.params`): the grammar, the bounds, the effective gains."""

import numpy as np
import pytest

from bioimp import adaptation, params
from bioimp.errors import BioimpError
from bioimp.sweep import execute, results, spec

JOINTS = ("S0", "S1", "E0", "E1", "W0", "W1", "W2")


@pytest.mark.parametrize(
    "name, kind, target, joint, factor, scale",
    [
        ("pi", "gain", "pi", None, False, "log"),
        ("delta", "gain", "delta", None, False, "linear"),
        ("beta.W2", "gain", "beta", "W2", False, "log"),
        ("alpha.scale", "gain", "alpha", None, True, "log"),
        ("u_init.E1", "gain", "u_init", "E1", False, "linear"),
        ("task.tau", "condition", "tau", None, False, "linear"),
        ("task.goal_offset.E1", "condition", "goal_offset", "E1", False, "linear"),
    ],
)
def test_parse(name, kind, target, joint, factor, scale):
    p = params.parse(name, JOINTS)
    assert (p.kind, p.target, p.joint, p.factor) == (kind, target, joint, factor)
    assert p.natural_scale == scale


@pytest.mark.parametrize(
    "name, message",
    [
        ("zeta", "'zeta' is not a gain"),
        ("beta.W9", "unknown joint 'W9'"),
        ("pi.W2", "pi is a scalar gain"),
        ("beta.W2.x", "too many parts"),
        ("task.wind", "unknown task condition"),
        ("task.tau.W2", "only task.goal_offset takes a joint"),
    ],
)
def test_bad_names(name, message):
    with pytest.raises(BioimpError, match=message):
        params.parse(name, JOINTS, where=f"axes.{name}")


@pytest.mark.parametrize(
    "name, good, bad",
    [
        ("mu", 0.5, 1.0),
        ("pi", 0.1, 0.0),
        ("beta.scale", 0.0, -0.1),
        ("task.tau", 0.5, 0.0),
        ("task.payload_mass", 0.0, -0.5),
        ("u_init", -3.0, np.inf),
    ],
)
def test_bounds(name, good, bad):
    p = params.parse(name, JOINTS)
    p.check([good], name)
    with pytest.raises(BioimpError, match=f"{name}: {bad:g} is not allowed"):
        p.check([bad], name)


def test_gain_fields_apply_values_then_factors_and_follow_k_min():
    base = adaptation.PAPER_GAINS["handover"]
    built = adaptation.make(7, **base, xp=np)
    ps = [params.parse(n, JOINTS) for n in ("beta.scale", "beta.W2", "k_min", "a")]
    values = {
        "beta.scale": np.array([2.0, 3.0]),
        "beta.W2": np.array([1.0, 1.0]),
        "k_min": np.array([20.0, 30.0]),
        "a": np.array([0.1, 0.2]),
    }
    f = params.gain_fields(base, built, ps, values, JOINTS)
    np.testing.assert_allclose(f["beta"][:, 6], [2.0, 3.0])  # set, then scaled
    np.testing.assert_allclose(f["beta"][0, :6], np.multiply(base["beta"][:6], 2.0))
    np.testing.assert_allclose(f["k_init"], f["k_min"])  # K starts at the swept K_min
    np.testing.assert_allclose(
        f["gamma"], [0.1, 0.2]
    )  # gamma follows a (Eq. 22's default)
    g = adaptation.make(7, **f, batch_shape=(2,), xp=np)
    assert g.batch_shape == (2,)
    cols = params.effective_columns(f, ps, JOINTS)
    assert set(cols) == {f"gains.beta.{j}" for j in JOINTS} | {
        f"gains.k_min.{j}" for j in JOINTS
    } | {"gains.a"}


def test_sweep_rows_carry_the_gains_simulated(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        "task = 'handover'\nduration = 0.02\nbackend = 'mujoco'\n[axes]\n"
        "'beta.scale' = { values = [0.5, 2.0] }\n"
    )
    execute.run(spec.load(path), tmp_path / "out", progress=False)
    table = results.load(tmp_path / "out")
    base = adaptation.PAPER_GAINS["handover"]["beta"]
    for j, joint in enumerate(JOINTS):
        np.testing.assert_allclose(
            table[f"gains.beta.{joint}"].to_numpy(), [0.5 * base[j], 2.0 * base[j]]
        )


def test_one_owner_of_the_gain_names():
    """The sweep spec takes its vocabulary from bioimp.params, which takes it from the law."""
    assert params.GAINS == adaptation.SCALAR_FIELDS + adaptation.JOINT_FIELDS
    assert set(params.GAINS) == set(adaptation.BOUNDS)
    assert set(adaptation.Gains.__dataclass_fields__) == set(params.GAINS)
    for name in ("SCALAR_GAINS", "JOINT_GAINS", "CONDITIONS"):
        assert not hasattr(spec, name), name
