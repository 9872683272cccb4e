"""Test set-up: bioimp is imported first so that its XLA flags are in place before JAX starts."""

import atexit
import os
import shutil
import tempfile

import numpy as np
import pytest

import bioimp

# one persistent compilation cache per test process, new each run: a program that several tests
# compile (the same model, options and shapes) compiles once. Set as BIOIMP_CACHE_DIR, so sweeps
# run in-process, the CLI's subprocesses and the notebooks' kernels use it too, and never the
# user's ~/.cache/bioimp. Removed when the process ends (about 25 MB a worker)
os.environ["BIOIMP_CACHE_DIR"] = tempfile.mkdtemp(prefix="bioimp-test-cache-")
atexit.register(shutil.rmtree, os.environ["BIOIMP_CACHE_DIR"], ignore_errors=True)
bioimp.enable_compilation_cache()

DT = 0.0005  # s, the paper's 2000 Hz control rate (Sec. 4)
NEUTRAL = np.array(
    [0.0, -0.55, 0.0, 0.75, 0.0, 1.26, 0.0]
)  # rad, baxter_interface neutral
REACH = np.array(
    [0.6, 0.3, -0.4, 0.5, 0.3, -0.4, 0.8]
)  # rad, a reach that moves every joint


@pytest.fixture(scope="package")
def baxter():
    return bioimp.robots.load("baxter_left")


@pytest.fixture(scope="package")
def smooth_demo():
    """Minimum-jerk reach plus a sine detour, 7 joints, 2000 Hz, 3 s (the issue's test movement)."""
    return bioimp.demos.reach_with_detour(
        NEUTRAL, NEUTRAL + REACH, 3.0, DT, amplitude=0.2
    )
