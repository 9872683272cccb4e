"""On a GPU (`pytest -m gpu`): MJX there against the C oracle, its gradient, and a sweep end to end.

Skipped where JAX sees no GPU; CI has none, so these run where a user installs `bioimp[cuda12]`.
"""

import jax
import numpy as np
import pytest

import bioimp
from bioimp import adaptation, demos, dmp
from bioimp.sweep import execute, results, spec

from .conftest import DT, NEUTRAL, REACH

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(jax.default_backend() != "gpu", reason="needs a GPU"),
]
PARITY_RTOL = (
    1e-3  # MJX float32 (full-precision products) against the float64 C engine, 1 s
)


@pytest.fixture(scope="module")
def reference():
    demo = demos.reach_with_detour(NEUTRAL, NEUTRAL + REACH, 1.0, DT, amplitude=0.2)
    return dmp.fit(demo, DT)


def _gains(n, seed=0):
    rng = np.random.default_rng(seed)
    return adaptation.paper(
        "pouring",
        pi=rng.uniform(0.8, 1.5, n),
        beta=rng.uniform(0.2, 5.0, (n, 7)),
        dtype=np.float32,
    )


def test_defaults_on_a_gpu(baxter):
    # the built-in arm is a serial chain: the chain backend (any other model: MJX)
    assert bioimp.sim.default_backend(baxter) == "chain"
    assert bioimp.sim.device_name().startswith("gpu:")
    assert bioimp.sim.mjx_backend.static_indexing("auto") == "slices"


def test_mjx_on_the_gpu_matches_the_c_oracle(baxter, reference):
    gains = _gains(16)
    c = bioimp.simulate(baxter, reference, gains, n_steps=2000, backend="mujoco")
    x = bioimp.simulate(baxter, reference, gains, n_steps=2000, backend="mjx")
    for name, want in c.metrics.items():
        got = np.asarray(x.metrics[name], float)
        want = np.asarray(want, float)
        np.testing.assert_allclose(
            got,
            want,
            rtol=PARITY_RTOL,
            atol=PARITY_RTOL * np.abs(want).max(),
            err_msg=name,
        )


def test_gradient_on_the_gpu_with_either_indexing(baxter, reference):
    """The slices workaround and MJX's gathers: the same gradient on the device."""
    gains = _gains(8, seed=1)

    def loss(g, mode):
        m = bioimp.simulate(
            baxter, reference, g, n_steps=300, backend="mjx", static_indexing=mode
        ).metrics
        return jax.numpy.mean(m["rmse"]) + 1e-3 * jax.numpy.mean(m["effort"])

    a = jax.grad(loss)(gains, "slices")
    b = jax.grad(loss)(gains, "gathers")
    for name in ("pi", "delta", "alpha", "beta"):
        x, y = np.asarray(getattr(a, name)), np.asarray(getattr(b, name))
        assert np.all(np.isfinite(x)) and np.abs(y).max() > 0, name
        np.testing.assert_allclose(
            x, y, rtol=1e-3, atol=1e-6 * np.abs(y).max(), err_msg=name
        )


def test_the_kept_program_runs_to_the_traced_values_on_the_gpu(reference, tmp_path):
    """The program read back from the compilation cache's folder (`bioimp.sim._programs`) gives
    the plain traced run's values, bit for bit, on the GPU too."""
    before = jax.config.jax_compilation_cache_dir
    gains = _gains(64)
    runs = []
    try:
        for cache in (str(tmp_path / "cache"), str(tmp_path / "cache"), None):
            jax.config.update("jax_compilation_cache_dir", cache)
            model = bioimp.robots.load("baxter_left")  # nothing of it cached in memory
            out = bioimp.simulate(model, reference, gains, n_steps=400, backend="mjx")
            runs.append({k: np.asarray(v) for k, v in out.metrics.items()})
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    assert (tmp_path / "cache" / "bioimp-programs").is_dir()
    for name in runs[0]:
        np.testing.assert_array_equal(runs[0][name], runs[2][name], err_msg=name)
        np.testing.assert_array_equal(runs[1][name], runs[2][name], err_msg=name)


def test_a_sweep_on_the_gpu(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text(
        "task = 'pouring'\ndesign = 'sobol'\nsamples = 512\nduration = 0.5\n[axes]\n"
        "pi = { range = [0.8, 1.6] }\n'beta.scale' = { range = [0.25, 4.0], scale = 'log' }\n"
    )
    meta = execute.run(spec.load(path), tmp_path / "out", progress=False)
    assert meta["backend"] == "chain" and meta["status"] == "complete"
    assert meta["events"][-1]["environment"]["jax_backend"] == "gpu"
    table = results.load(tmp_path / "out")
    assert table.num_rows == 512 and not any(table["diverged"].to_pylist())
