"""MJX's static indexing as slices (`bioimp.sim._mjx_static_index`): same values, fewer gathers."""

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from mujoco.mjx._src import math as mjx_math
from mujoco.mjx._src import scan as mjx_scan

from bioimp import bench
from bioimp.errors import BioimpError
from bioimp.sim import _mjx_static_index as msi
from bioimp.sim import mjx_backend
from bioimp.sim._control import SimOptions


@pytest.mark.parametrize(
    "idx",
    [
        [0],
        [3],
        [0, 1, 2],
        [2, 3, 4],
        [0, 0, 1],
        [4, 5, 0, 1],
        [[0, 1], [2, 3]],
        [[1], [1]],
        [5, 4, 3, 2, 1, 0],  # six runs: more than MAX_RUNS
        [0, -1],  # MJX's _index marks a missing id -1, which its take wraps
    ],
)
def test_take_equals_mjx_take(idx):
    idx = np.asarray(idx, np.int32)
    x = jnp.asarray(np.random.default_rng(0).normal(size=(6, 3, 2)), jnp.float32)
    got = msi._take({"a": x, "b": x[:, 0]}, idx)
    want = msi._originals["take"]({"a": x, "b": x[:, 0]}, idx)
    for k in got:
        np.testing.assert_array_equal(got[k], want[k])
    fallback = len(msi.runs(idx.ravel())) > msi.MAX_RUNS or idx.min() < 0
    assert (msi.take_rows(x, idx) is None) == fallback


def test_runs():
    assert msi.runs(np.array([0, 1, 2, 5, 6, 3])) == [(0, 3), (5, 7), (3, 4)]
    assert msi.runs(np.array([1, 1])) == [(1, 2), (1, 2)]


def test_axis_angle_to_quat_and_segment_sum_equal_mjx():
    rng = np.random.default_rng(1)
    for _ in range(5):
        axis, angle = jnp.asarray(rng.normal(size=3)), jnp.asarray(rng.normal())
        np.testing.assert_array_equal(
            msi._axis_angle_to_quat(axis, angle),
            msi._originals["axis_angle_to_quat"](axis, angle),
        )
    data = jnp.asarray(rng.normal(size=(4, 3)))
    for ids, n in (
        (np.arange(4), 4),
        (np.array([0, 0, 1, 3]), 4),
        (np.array([1, 0, 2, 3]), 4),
    ):
        np.testing.assert_array_equal(
            msi._segment_sum(data, ids, n), msi._originals["segment_sum"](data, ids, n)
        )


def test_where_the_slices_are_used(monkeypatch):
    monkeypatch.delenv(msi.INDEXING_ENV, raising=False)
    assert msi.wanted() == (jax.default_backend() != "cpu")  # auto: not on the CPU
    for mode, want in (("slices", True), ("gathers", False)):
        monkeypatch.setenv(msi.INDEXING_ENV, mode)
        assert msi.wanted() is want
    monkeypatch.setenv(msi.INDEXING_ENV, "scatter")
    with pytest.raises(
        BioimpError, match="BIOIMP_MJX_INDEXING='scatter'.*auto, slices, gathers"
    ):
        msi.wanted()
    monkeypatch.setenv(msi.INDEXING_ENV, "gathers")
    with msi.patched():
        assert mjx_scan._take is msi._originals["take"]


def test_patched_installs_only_inside_the_block(monkeypatch):
    monkeypatch.setenv(msi.INDEXING_ENV, "slices")
    before = (mjx_scan._take, mjx_math.axis_angle_to_quat, jax.ops.segment_sum)
    with pytest.raises(RuntimeError), msi.patched():
        assert mjx_scan._take is msi._take
        assert mjx_math.axis_angle_to_quat is msi._axis_angle_to_quat
        assert jax.ops.segment_sum is msi._segment_sum
        with msi.patched():  # nested (a rollout traced inside another's trace)
            pass
        assert mjx_scan._take is msi._take
        raise RuntimeError("restored after an error too")
    assert (mjx_scan._take, mjx_math.axis_angle_to_quat, jax.ops.segment_sum) == before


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


def test_rollout_values_unchanged_with_far_fewer_gathers_under_grad(monkeypatch):
    """The loop's values with and without the replacements, and the indexing left under grad.

    (The MJX-vs-C parity and finite-difference tests of tests/test_sim.py run with them too.)
    """
    model, params, gains = bench.workload(2)
    plant = mjx_backend.Plant(model)
    opts = SimOptions(n_steps=20)

    def run():  # new functions each time: jit and make_jaxpr cache traces per function
        def metrics(g):
            return jax.vmap(lambda gg: mjx_backend.rollout(plant, opts, gg, params)[0])(
                g
            )

        def loss(g):
            m = metrics(g)
            return jnp.sum(m["rmse"]) + 1e-3 * jnp.sum(m["effort"])

        counts = _primitive_counts(
            jax.make_jaxpr(jax.grad(loss))(gains).jaxpr, collections.Counter()
        )
        n = sum(counts[p] for p in ("gather", "scatter-add", "scatter"))
        return jax.jit(metrics)(gains), n

    monkeypatch.setenv(msi.INDEXING_ENV, "slices")
    m, n = run()
    monkeypatch.setenv(msi.INDEXING_ENV, "gathers")
    m0, n0 = run()
    for k in ("rmse", "effort", "stiffness_final", "max_abs_error"):
        np.testing.assert_allclose(m[k], m0[k], rtol=1e-6)
    assert n < n0 / 5, (n, n0)  # 50 against 638 when written
