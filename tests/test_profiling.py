"""The kernel summary of a profiler trace (`bioimp.profiling`), on a known trace and a real one."""

import gzip
import json

import jax
import jax.numpy as jnp

from bioimp import profiling


def _write_trace(path, events):
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_summary_counts_device_kernels_only(tmp_path):
    meta = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {
            "ph": "M",
            "pid": 2,
            "name": "process_name",
            "args": {"name": "/device:GPU:0"},
        },
    ]
    kernels = [  # two steps: a 3 us and a 1 us kernel each, with 1 us gaps
        {"ph": "X", "pid": 2, "tid": 7, "ts": t, "dur": d, "name": n}
        for t, d, n in [
            (0, 3, "fusion_a"),
            (4, 1, "cusolver"),
            (6, 3, "fusion_a"),
            (10, 1, "cusolver"),
        ]
    ]
    host = [{"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 100, "name": "python"}]
    path = tmp_path / "perfetto_trace.json.gz"
    _write_trace(path, meta + kernels + host)
    s = profiling.summarize(str(path), steps=2)
    assert s["devices"] == ["/device:GPU:0"] and s["kernels"] == 4
    assert s["kernels_per_step"] == 2 and s["kernel_us"] == 8 and s["span_us"] == 11
    assert abs(s["busy"] - 8 / 11) < 1e-12 and s["us_per_step"] == 5.5
    assert [k["name"] for k in s["top"]] == ["fusion_a", "cusolver"]
    assert s["top"][0] == dict(
        name="fusion_a", count=2, per_step=1, total_us=6, mean_us=3
    )
    assert "4 kernels (2.0 per step)" in profiling.format_summary(s)


def test_trace_of_a_real_program(tmp_path):
    """On the CPU there is no device process: the summary says so instead of failing."""
    f = jax.jit(lambda x: jnp.sin(x) @ x)
    path = profiling.trace(f, (jnp.ones((64, 64)),), str(tmp_path))
    s = profiling.summarize(path, steps=1)
    assert any(p.startswith("/host:") for p in s["processes"])
    if jax.default_backend() == "cpu":
        assert s["devices"] == [] and s["kernels"] == 0 and s["busy"] == 0.0
    else:
        assert s["kernels"] > 0
