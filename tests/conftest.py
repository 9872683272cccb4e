"""Test set-up: bioimp is imported first so that its XLA flags are in place before JAX starts."""

import atexit
import contextlib
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile

# XLA:CPU compiles the tests' programs with LLVM's optimisations off: the same HLO programs
# compile faster, and compiling is about half of the suite's time (the test command ran in 639 s
# against 809 s on a 2-core host). Values may round differently from an optimised build, which
# every comparison of two programs already allows for (CI hosts differ too). A level the caller
# set is kept; the CLI's subprocesses and the notebooks' kernels inherit it.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import bioimp  # noqa: E402

# one persistent compilation cache per test process, new each run: a program that several tests
# compile (the same model, options and shapes) compiles once. Set as BIOIMP_CACHE_DIR, so sweeps
# run in-process, the CLI's subprocesses and the notebooks' kernels use it too, and never the
# user's ~/.cache/bioimp. Removed when the process ends (about 25 MB a worker)
os.environ["BIOIMP_CACHE_DIR"] = tempfile.mkdtemp(prefix="bioimp-test-cache-")
atexit.register(shutil.rmtree, os.environ["BIOIMP_CACHE_DIR"], ignore_errors=True)
bioimp.enable_compilation_cache()


@contextlib.contextmanager
def xla_compiles():
    """The list of XLA backend compiles (their event names) made inside the block."""
    from jax import monitoring

    events = []
    active = [True]

    def listener(name, secs, **kwargs):
        if active[0] and name == "/jax/core/compile/backend_compile_duration":
            events.append(name)

    monitoring.register_event_duration_secs_listener(listener)
    try:
        yield events
    finally:
        active[0] = False  # jax.monitoring has no public way to remove a listener


DT = 0.0005  # s, the paper's 2000 Hz control rate (Sec. 4)
NEUTRAL = np.array(
    [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]
)  # rad, baxter_interface neutral
REACH = np.array(
    [0.6, 0.3, -0.4, 0.5, 0.3, -0.4, 0.8]
)  # rad, a reach that moves every joint
# a task on a three-hinge arm (joints j1-j3, `tests/data/small_arm/`), for the tests whose
# property does not depend on the arm (fits, studies, autodiff, how sweeps run): its JAX programs
# are smaller than the Baxter arm's, and those tests take a third to a half of the time they took
# on the Baxter tasks (`pytest --durations`, 2 cores)
SMALL_ARM_TASK = str(pathlib.Path(__file__).parent / "data" / "small_arm" / "task.toml")


@pytest.fixture(scope="package")
def baxter():
    return bioimp.robots.load("baxter_left")


@pytest.fixture(scope="package")
def small_arm():
    """The small arm's task (`SMALL_ARM_TASK`): its model, DMP reference and gains (a dict)."""
    task = bioimp.tasks.get(SMALL_ARM_TASK)
    return task.model(), task.reference(), task.gains


@pytest.fixture(scope="package")
def smooth_demo():
    """Minimum-jerk reach plus a sine detour, 7 joints, 2000 Hz, 3 s (the issue's test movement)."""
    return bioimp.demos.reach_with_detour(
        NEUTRAL, NEUTRAL + REACH, 3.0, DT, amplitude=0.2
    )


def fresh_python(code: str) -> str:
    """``code`` run in a fresh interpreter (nothing imported yet); its stdout. Raises where it
    fails."""
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
