"""The MJX program kept on disk (`bioimp.sim._programs`): a later process reads it back instead
of tracing it, and runs it to the same values, bit for bit."""

import dataclasses
import json
import subprocess
import sys
import warnings
import weakref

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import bioimp
from bioimp import adaptation, demos, dmp, sim
from bioimp.sim import _programs, mjx_backend
from bioimp.sweep import execute, store
from bioimp.sweep import spec as sweep_spec

from .conftest import DT, SMALL_ARM_TASK

ARM = """
<mujoco>
  <option timestep="0.0005" integrator="Euler"/>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" type="hinge" axis="0 1 0" damping="0.5"/>
      <geom type="capsule" fromto="0 0 0 0.3 0 0" size="0.03" mass="{mass}"/>
      <body name="fore" pos="0.3 0 0">
        <joint name="elbow" type="hinge" axis="0 1 0" damping="0.5"/>
        <geom type="capsule" fromto="0 0 0 0.25 0 0" size="0.025" mass="0.8"/>
        <site name="ee" pos="0.25 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-60 60"/>
    <motor joint="elbow" ctrlrange="-40 40"/>
  </actuator>
</mujoco>
"""
N_STEPS = 60


def _arm(tmp_path, mass=1.2):
    """A new model object of the two-link arm: nothing of it is cached in this process."""
    path = tmp_path / f"arm_{mass}.xml"
    path.write_text(ARM.format(mass=mass))
    return bioimp.robots.load(path)


@pytest.fixture(scope="module")
def reference():
    demo = demos.minimum_jerk([0.0, 0.3], [0.4, -0.2], 0.1, DT)
    return dmp.fit(demo, DT)


def _gains(seed=0):
    rng = np.random.default_rng(seed)
    return adaptation.make(
        2,
        pi=rng.uniform(0.8, 1.5, 3),
        delta=0.01,
        alpha=rng.uniform(2, 8, (3, 2)),
        beta=rng.uniform(0.5, 5, (3, 2)),
        a=0.2,
        b=10.0,
        k_min=5.0,
        k_max=200.0,
    )


def _run(model, reference, gains=None, **kwargs):
    """Every input kind a sweep passes: a DMP with a goal per configuration, force profiles
    mixed per configuration."""
    gains = _gains() if gains is None else gains
    force = np.zeros((2, N_STEPS, 3))
    force[0, :, 2], force[1, :, 0] = -5.0, 3.0
    out = bioimp.simulate(
        model,
        reference,
        gains,
        n_steps=kwargs.pop("n_steps", N_STEPS),
        backend="mjx",
        force=force,
        force_weights=np.linspace(0.5, 1.5, 6).reshape(3, 2),
        goal=np.asarray(reference.goal) + np.linspace(-0.05, 0.05, 3)[:, None],
        **kwargs,
    )
    return {k: np.asarray(v) for k, v in out.metrics.items()}


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """A compilation cache of the test's own (the tests' cache back afterwards) and an empty
    table of programs read in this process; yields the cache's programs folder."""
    before = jax.config.jax_compilation_cache_dir
    bioimp.enable_compilation_cache(str(tmp_path / "cache"))
    monkeypatch.setattr(sim, "_PLANTS", weakref.WeakKeyDictionary())
    monkeypatch.setattr(_programs, "_WARNED", set())
    try:
        yield tmp_path / "cache" / _programs.FOLDER
    finally:
        jax.config.update("jax_compilation_cache_dir", before)


def _new_process(monkeypatch):
    """This process as a new one sees it: no model put on the device and no program read yet,
    and a trace of the loop fails."""
    monkeypatch.setattr(sim, "_PLANTS", weakref.WeakKeyDictionary())

    def no_trace(*args, **kwargs):
        raise AssertionError("the loop was traced")

    monkeypatch.setattr(mjx_backend, "rollout", no_trace)


def _assert_identical(a, b):
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_a_later_process_runs_the_kept_program_untraced_to_the_same_values(
    tmp_path, reference, folder, monkeypatch
):
    first = _run(_arm(tmp_path), reference)
    (kept,) = folder.iterdir()
    assert kept.suffix == ".jaxexport"
    # a plain traced run of the same inputs, without any kept program
    jax.config.update("jax_compilation_cache_dir", None)
    traced = _run(_arm(tmp_path), reference)
    jax.config.update("jax_compilation_cache_dir", str(folder.parent))
    _new_process(monkeypatch)
    again = _run(_arm(tmp_path), reference)
    _assert_identical(first, traced)
    _assert_identical(again, traced)
    # other values of the same shapes: the same program
    other = _run(_arm(tmp_path), reference, _gains(seed=1))
    assert not np.array_equal(other["rmse"], again["rmse"])
    assert len(list(folder.iterdir())) == 1


def test_the_chain_kernels_program_is_kept_too(small_arm, folder, monkeypatch):
    """The chain backend's Pallas kernel (a Triton call on a GPU, its interpreter here) is kept
    and read back untraced by a later process, to the same values; under its own key, beside
    the XLA loop's program of the same inputs."""
    from bioimp.sim import _chain_kernel

    model, reference, fields = small_arm
    gains = adaptation.make(3, **fields, batch_shape=(3,))
    gains = dataclasses.replace(gains, pi=jnp.asarray([0.9, 1.0, 1.3], jnp.float32))

    def run(kernel):
        out = bioimp.simulate(
            model, reference, gains, n_steps=20, backend="chain", kernel=kernel
        )
        return {k: np.asarray(v) for k, v in out.metrics.items()}

    first = run("pallas")
    assert len(list(folder.iterdir())) == 1
    # inputs committed to the device (a kept program's outputs, fed back) run the one
    # compiled program that fresh ones do
    gains = jax.device_put(gains, jax.devices()[0])
    _assert_identical(run("pallas"), first)
    (program,) = sim._plant_and_cache(model, "off", "chain")[2].values()
    assert program._cache_size() == 1
    monkeypatch.setattr(sim, "_PLANTS", weakref.WeakKeyDictionary())

    def no_trace(*args, **kwargs):
        raise AssertionError("the kernel was traced")

    monkeypatch.setattr(_chain_kernel, "_forward_kernel", no_trace)
    _assert_identical(run("pallas"), first)
    run("xla")
    assert len(list(folder.iterdir())) == 2


def test_a_damaged_program_file_is_exported_again(
    tmp_path, reference, folder, monkeypatch
):
    first = _run(_arm(tmp_path), reference)
    (kept,) = folder.iterdir()
    blob = kept.read_bytes()
    at = len(blob) // 2
    for damaged in (
        b"not a program",
        blob[:at] + bytes([blob[at] ^ 1]) + blob[at + 1 :],  # a flipped bit
        blob[:at],  # truncated
        b"",
    ):
        kept.write_bytes(damaged)
        assert _programs._read(str(kept)) is None, damaged[:40]
    monkeypatch.setattr(sim, "_PLANTS", weakref.WeakKeyDictionary())
    chex.clear_trace_counter()
    monkeypatch.setattr(
        mjx_backend, "rollout", chex.assert_max_traces(mjx_backend.rollout, n=1)
    )
    _assert_identical(_run(_arm(tmp_path), reference), first)
    assert _programs._read(str(kept)) is not None  # replaced by the program again


def test_the_key_follows_what_the_program_depends_on(tmp_path, reference, folder):
    biomimetic = _run(_arm(tmp_path), reference)
    _run(_arm(tmp_path), reference, _gains(seed=2))  # values: the same program
    _run(_arm(tmp_path), reference, dataclasses.replace(_gains(), pi=jnp.ones(3)))
    assert len(list(folder.iterdir())) == 1
    # an option that changes no shape: a program of its own, which runs that option
    original = _run(_arm(tmp_path), reference, law="original")
    assert len(list(folder.iterdir())) == 2
    jax.config.update("jax_compilation_cache_dir", None)
    _assert_identical(original, _run(_arm(tmp_path), reference, law="original"))
    jax.config.update("jax_compilation_cache_dir", str(folder.parent))
    assert not np.array_equal(original["rmse"], biomimetic["rmse"])
    heavier = _run(_arm(tmp_path, mass=2.0), reference)  # the model's content
    assert len(list(folder.iterdir())) == 3
    assert not np.array_equal(heavier["rmse"], biomimetic["rmse"])


def test_traced_calls_trace_as_before(tmp_path, reference, folder):
    """Inside jax.jit (as inside jax.grad, whose gradients through simulate the other test
    files check with the tests' cache on) the inputs are tracers: nothing is kept."""
    model = _arm(tmp_path)
    run = jax.jit(
        lambda g: bioimp.simulate(
            model, reference, g, n_steps=N_STEPS, backend="mjx"
        ).metrics["rmse"]
    )
    assert np.all(np.isfinite(np.asarray(run(_gains()))))
    assert not folder.exists()


def test_a_program_jax_cannot_export_is_traced_with_one_warning(
    tmp_path, reference, folder, monkeypatch
):
    def refuse(fn, **kwargs):
        raise ValueError("a custom call without a stability guarantee")

    monkeypatch.setattr(_programs.export, "export", refuse)
    model = _arm(tmp_path)
    with pytest.warns(UserWarning, match="could not be kept on disk.*custom call"):
        first = _run(model, reference)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = _run(model, reference)
    _assert_identical(first, again)
    assert not folder.exists()


def test_without_a_compilation_cache_or_off_its_device_nothing_is_kept(
    tmp_path, reference, folder
):
    with jax.default_device(jax.devices()[0]):  # placed by the caller: traced as before
        placed = _run(_arm(tmp_path), reference)
    assert not folder.exists()
    jax.config.update("jax_compilation_cache_dir", None)
    assert _programs.directory() is None
    _assert_identical(_run(_arm(tmp_path), reference), placed)
    assert not folder.exists()


def test_a_folder_that_cannot_be_written_costs_the_keeping_not_the_run(
    tmp_path, reference, folder
):
    folder.parent.mkdir(parents=True, exist_ok=True)
    folder.write_text("a file where the folder would be")
    with pytest.warns(UserWarning, match="could not be written"):
        first = _run(_arm(tmp_path), reference)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        again = _run(_arm(tmp_path), reference)  # traced again, and no second warning
    _assert_identical(first, again)
    assert folder.read_text() == "a file where the folder would be"


# a process of its own: its first run exports the program, a second process must run it untraced
CHILD = """
import json, sys
import numpy as np
import bioimp
from bioimp import adaptation, demos, dmp
from bioimp.sim import mjx_backend

if sys.argv[2] == "read":
    def no_trace(*args, **kwargs):
        raise AssertionError("the loop was traced")
    mjx_backend.rollout = no_trace
bioimp.enable_compilation_cache(sys.argv[1])
model = bioimp.robots.load(sys.argv[3])
reference = dmp.fit(demos.minimum_jerk([0.0, 0.3], [0.4, -0.2], 0.1, 0.0005), 0.0005)
gains = adaptation.make(2, pi=[1.0, 1.3], delta=0.01, alpha=5.0, beta=2.0, a=0.2, b=10.0,
                        k_min=5.0, k_max=200.0)
out = bioimp.simulate(model, reference, gains, n_steps=40, backend="mjx")
print(json.dumps({k: np.asarray(v).tolist() for k, v in out.metrics.items()}))
"""


def test_a_second_process_reads_the_program_back_untraced(tmp_path):
    arm = tmp_path / "arm.xml"
    arm.write_text(ARM.format(mass=1.2))
    cache = tmp_path / "cache"

    def child(mode):
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(cache), mode, str(arm)],
            capture_output=True,
            text=True,
            timeout=600,
        )
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    exported = child("export")
    assert len(list((cache / _programs.FOLDER).iterdir())) == 1
    assert child("read") == exported


SWEEP = f"""
name = "kept"
task = '{SMALL_ARM_TASK}'
design = "lhs"
samples = 6
seed = 3
duration = 0.05
backend = "mjx"
chunk_size = 4
[axes]
pi = {{ range = [1.0, 1.6] }}
"task.payload_mass" = {{ range = [0.0, 1.0] }}
"task.goal_offset.j2" = {{ values = [-0.05, 0.0, 0.05] }}
"""


def test_a_sweep_writes_the_same_rows_with_the_program_read_back(
    tmp_path, folder, monkeypatch
):
    path = tmp_path / "kept.toml"
    path.write_text(SWEEP)
    spec = sweep_spec.load(path)
    monkeypatch.delenv("BIOIMP_CACHE_DIR")
    execute.run(spec, tmp_path / "exported", progress=False)
    assert len(list(folder.iterdir())) == 1
    rollout = mjx_backend.rollout
    _new_process(monkeypatch)
    execute.run(spec, tmp_path / "read_back", progress=False)
    monkeypatch.setattr(mjx_backend, "rollout", rollout)
    monkeypatch.setattr(_programs, "usable", lambda args: False)
    execute.run(spec, tmp_path / "traced", progress=False)

    def digests(name):
        files = store.chunk_files(str(tmp_path / name))
        return [store.rows_digest(store.read_chunk(f)) for f in files]

    assert len(digests("traced")) == 2
    assert digests("exported") == digests("traced") == digests("read_back")
