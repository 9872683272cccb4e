"""The XLA:CPU flag bioimp sets before JAX starts: vmapped MJX on the CPU runs up to 1000x
slower with XLA's fusion emitters on."""

import os
import subprocess
import sys

from bioimp import _xla


def test_flag_is_set_for_this_process():
    assert _xla.CPU_FUSION_FLAG in os.environ["XLA_FLAGS"]


def test_version_gate():
    assert _xla.jaxlib_knows_flag("0.10.2")
    assert not _xla.jaxlib_knows_flag("0.11.2")  # XLA there aborts on the unknown flag
    assert not _xla.jaxlib_knows_flag("0.4.30")


def test_user_value_is_kept_and_fresh_process_gets_flag():
    code = "import bioimp, os; print(os.environ['XLA_FLAGS'])"
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True
    )
    assert out.stdout.strip() == _xla.CPU_FUSION_FLAG
    env["XLA_FLAGS"] = "--xla_cpu_use_fusion_emitters=true"
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True
    )
    assert out.stdout.strip() == "--xla_cpu_use_fusion_emitters=true"
