"""MJX's static indexing as slices (`bioimp.sim._mjx_static_index`): same values, fewer gathers."""

import collections
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import scan as mjx_scan

from bioimp import adaptation, bench, tasks
from bioimp.errors import BioimpError
from bioimp.sim import SimOptions, mjx_backend
from bioimp.sim import _mjx_static_index as msi

from .conftest import SMALL_ARM_TASK


@pytest.mark.parametrize(
    "idx, as_slices",
    [
        ([0], True),  # MJX's own shortcut skips runs from 0: every level of a chain
        ([3], True),
        ([0, 1, 2], True),
        ([2, 3, 4], True),
        ([0, 0, 1], True),
        ([4, 5, 0, 1], True),
        ([[0, 1], [2, 3]], True),
        ([[1], [1]], True),
        (0, True),  # 0-d
        ([5, 4, 3, 2, 1, 0], False),  # six runs: more than MAX_RUNS
        ([0, -1], False),  # MJX's _index marks a missing id -1, which its take wraps
        ([4, 5, 6], False),  # out of range (6 rows)
        ([], False),
    ],
)
def test_take_equals_mjx_take(idx, as_slices):
    idx = np.asarray(idx, np.int32)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(6, 3, 2)), jnp.float32)
    tree = {"a": x, "b": x[:, 0]}
    if np.all(
        idx < 6
    ):  # a numpy leaf (numpy refuses out-of-range indices in MJX's take too)
        tree["c"] = np.asarray(x)
    got, want = msi._take(tree, idx), msi._originals["take"](tree, idx)
    for k in tree:
        assert type(got[k]) is type(want[k]) and got[k].dtype == want[k].dtype
        np.testing.assert_array_equal(got[k], want[k])
    assert (msi.take_rows(x, idx) is not None) == as_slices


def test_take_hands_odd_inputs_to_mjx():
    empty = jnp.zeros((0, 3))
    assert (
        msi._take(empty, np.array([0])) is empty
    )  # MJX returns an empty leaf as it is
    x = jnp.arange(6.0)
    with pytest.raises(TypeError):  # MJX's take refuses float indices; so does this one
        msi._take(x, np.array([1.0, 2.0]))


def test_runs():
    assert msi.runs(np.array([0, 1, 2, 5, 6, 3])) == [(0, 3), (5, 7), (3, 4)]
    assert msi.runs(np.array([1, 1])) == [(1, 2), (1, 2)]


def _primitives(fn, *args) -> set[str]:
    return set(
        _primitive_counts(jax.make_jaxpr(fn)(*args).jaxpr, collections.Counter())
    )


def test_axis_angle_to_quat_and_segment_sum_equal_mjx_without_scatters():
    rng = np.random.default_rng(1)
    for _ in range(5):
        axis, angle = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal())
        got = msi._axis_angle_to_quat(axis, angle)
        want = msi._originals["axis_angle_to_quat"](axis, angle)
        assert got.dtype == want.dtype
        np.testing.assert_array_equal(got, want)
    assert not {"scatter", "gather"} & _primitives(msi._axis_angle_to_quat, axis, angle)
    data = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
    for ids, n in (
        (np.arange(4), 4),  # the identity: no scatter-add
        (np.array([0, 0, 1, 3]), 4),
        (np.array([1, 0, 2, 3]), 4),
        (np.arange(4), 5),
    ):
        got = msi._segment_sum(data, ids, n)
        want = msi._originals["segment_sum"](data, ids, n)
        assert got.dtype == want.dtype and got.weak_type == want.weak_type
        np.testing.assert_array_equal(got, want)
    identity = lambda d: msi._segment_sum(d, np.arange(4), 4)
    assert "scatter-add" not in _primitives(identity, data)
    weak = msi._segment_sum(
        jnp.asarray([1.0, 2.0]), np.arange(2), 2
    )  # a weakly typed input
    assert not weak.weak_type  # typed like JAX's sum


def test_where_the_slices_are_used():
    assert msi.wanted("auto") == (jax.default_backend() != "cpu")  # not on the CPU
    assert msi.wanted("slices") is True and msi.wanted("gathers") is False
    with pytest.raises(
        BioimpError,
        match="static_indexing: 'scatter' is not one of auto, slices, gathers",
    ):
        msi.wanted("scatter")
    with msi.patched("gathers"):
        assert mjx_scan._take is msi._originals["take"]
    with pytest.raises(BioimpError, match="static_indexing"):
        SimOptions(n_steps=1, static_indexing="scatter")


def test_another_mujoco_mjx_falls_back_to_its_own_code_with_one_warning(monkeypatch):
    monkeypatch.setattr(msi, "CHECKED_MJX_VERSION", "0.0.1")
    monkeypatch.setattr(msi, "_warned", [])
    with pytest.warns(RuntimeWarning, match="checked against 0.0.1"):
        assert msi.wanted("slices") is False
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per process, not per trace
        with msi.patched("slices"):
            assert mjx_scan._take is msi._originals["take"]
    monkeypatch.setattr(msi, "CHECKED_MJX_VERSION", "3.17.0")
    monkeypatch.delattr(mjx_scan, "_take")  # a release that renamed it
    monkeypatch.setattr(msi, "_warned", [])
    with pytest.warns(RuntimeWarning, match="_take not found"):
        assert msi.wanted("slices") is False


def test_patched_puts_back_what_it_found(monkeypatch):
    spy = lambda obj, idx: obj
    monkeypatch.setattr(mjx_scan, "_take", spy)
    with msi.patched("slices"):
        assert mjx_scan._take is msi._take
    assert mjx_scan._take is spy


def test_patched_installs_only_inside_the_block_and_only_in_mjx():
    before = (mjx_scan._take, mjx_math.axis_angle_to_quat, mjx_scan.jax)
    assert before == (msi._originals["take"], msi._originals["axis_angle_to_quat"], jax)
    with pytest.raises(RuntimeError), msi.patched("slices"):
        assert mjx_scan._take is msi._take
        assert mjx_math.axis_angle_to_quat is msi._axis_angle_to_quat
        assert mjx_scan.jax.ops.segment_sum is msi._segment_sum  # MJX's tree sums
        assert mjx_scan.jax.numpy is jax.numpy  # everything else is JAX's
        assert jax.ops.segment_sum is msi._originals["segment_sum"]  # and JAX untouched
        with msi.patched("slices"):  # nested (a rollout traced inside another's trace)
            pass
        assert mjx_scan._take is msi._take
        raise RuntimeError("restored after an error too")
    assert (mjx_scan._take, mjx_math.axis_angle_to_quat, mjx_scan.jax) == before


def _primitive_counts(jaxpr, counts):
    for eqn in jaxpr.eqns:
        counts[eqn.primitive.name] += 1
        for p in eqn.params.values():
            for sub in p if isinstance(p, (tuple, list)) else (p,):
                if hasattr(sub, "eqns"):
                    _primitive_counts(sub, counts)
                elif hasattr(sub, "jaxpr"):
                    inner = sub.jaxpr
                    _primitive_counts(
                        inner if hasattr(inner, "eqns") else inner.jaxpr, counts
                    )
    return counts


def _small_arm_workload():
    """The small arm's task (`SMALL_ARM_TASK`): its model, DMP reference and two gain sets."""
    task = tasks.get(SMALL_ARM_TASK)
    gains = adaptation.make(
        3,
        **{
            **task.gains,
            "beta": np.asarray(task.gains["beta"]) * np.array([[1.0], [1.5]]),
            "pi": np.array([1.1, 1.3]),
        },
    )
    return task.model(), task.reference(), gains


def _slices_against_gathers(run_gradient: bool, small: bool = False):
    """Slices against MJX's gathers on the loop: (metrics, gradient or None, indexing ops left
    in the gradient's jaxpr) per mode."""
    model, params, gains = _small_arm_workload() if small else bench.workload(2)
    plant = mjx_backend.Plant(model)

    def run(
        mode,
    ):  # new functions each time: jit and make_jaxpr cache traces per function
        def metrics(g):
            opts = SimOptions(n_steps=20, static_indexing=mode)
            return jax.vmap(lambda gg: mjx_backend.rollout(plant, opts, gg, params)[0])(
                g
            )

        def loss(g):
            m = metrics(g)
            return jnp.sum(m["rmse"]) + 1e-3 * jnp.sum(m["effort"]), m

        grad = jax.grad(loss, has_aux=True)
        counts = _primitive_counts(
            jax.make_jaxpr(grad)(gains).jaxpr, collections.Counter()
        )
        n = sum(counts[p] for p in ("gather", "scatter-add", "scatter"))
        if run_gradient:
            g, m = jax.jit(grad)(gains)
        else:
            g, m = None, jax.jit(metrics)(gains)
        return m, g, n

    return run("slices"), run("gathers")


def test_rollout_values_unchanged_with_far_fewer_gathers_in_the_gradient():
    """The loop's values with slices equal those with MJX's gathers, and the gradient's jaxpr
    keeps a fifth of the indexing operations at most, on the small arm (traced, not compiled:
    the gradient's values on the Baxter arm are the slow test below and the GPU test's)."""
    (m, _, n), (m0, _, n0) = _slices_against_gathers(run_gradient=False, small=True)
    for k in ("rmse", "effort", "stiffness_final", "max_abs_error"):
        np.testing.assert_allclose(m[k], m0[k], rtol=1e-6)
    assert n < n0 / 5, (n, n0)  # 27 against 308 when written (Baxter: 50 against 638)


@pytest.mark.slow  # two gradient compiles, ~55 s on 2 cores; run with -m slow
def test_rollout_values_and_gradients_unchanged_with_far_fewer_gathers():
    """Slices against MJX's gathers: the loop's values and gradients, and the indexing left."""
    (m, g, n), (m0, g0, n0) = _slices_against_gathers(run_gradient=True)
    for k in ("rmse", "effort", "stiffness_final", "max_abs_error"):
        np.testing.assert_allclose(m[k], m0[k], rtol=1e-6)
    for name in ("pi", "delta", "alpha", "beta", "a", "b"):
        a, b = getattr(g, name), getattr(g0, name)
        # (K stays at K_min over these 20 steps, so beta, a and b have no effect yet)
        assert np.all(np.isfinite(a)) and (
            name not in ("pi", "delta", "alpha") or np.all(b != 0)
        )
        np.testing.assert_allclose(
            a, b, rtol=1e-4, atol=1e-6 * np.abs(b).max(), err_msg=name
        )
    assert n < n0 / 5, (n, n0)  # 50 against 638 when written
