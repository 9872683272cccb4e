"""The kernel summary of a profiler trace (`bioimp.bench.profiling`), on a known trace and a
real one."""

import gzip
import json
import os

import jax
import jax.numpy as jnp
import pytest

from bioimp.bench import profiling


def _write_trace(path, events):
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_summary_counts_device_kernels_only(tmp_path):
    thread = lambda tid, name: {
        "ph": "M",
        "pid": 2,
        "tid": tid,
        "name": "thread_name",
        "args": {"name": name},
    }
    meta = [
        {"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/host:CPU"}},
        {
            "ph": "M",
            "pid": 2,
            "name": "process_name",
            "args": {"name": "/device:GPU:0"},
        },
        thread(7, "Stream #7(Compute)"),
        thread(8, "Stream #8(Compute)"),
        thread(9, "XLA Ops"),
    ]
    event = lambda tid, t, d, n: {
        "ph": "X",
        "pid": 2,
        "tid": tid,
        "ts": t,
        "dur": d,
        "name": n,
    }
    kernels = [  # two steps: a 3 us and a 1 us kernel each, with 1 us gaps, on stream 7
        event(7, t, d, n)
        for t, d, n in [
            (0, 3, "fusion_a"),
            (4, 1, "cusolver"),
            (6, 3, "fusion_a"),
            (10, 1, "cusolver"),
        ]
    ]
    others = [
        event(
            8, 1, 1.5, "fusion_b"
        ),  # a kernel on another stream, overlapping fusion_a
        event(8, 4.5, 0.5, "MemcpyDtoD"),  # a copy: not a kernel
        event(9, 0, 11, "fusion_a"),  # a derived per-op line: not counted again
        {"ph": "X", "pid": 1, "tid": 1, "ts": 0, "dur": 100, "name": "python"},
    ]
    path = tmp_path / "perfetto_trace.json.gz"
    _write_trace(path, meta + kernels + others)
    s = profiling.summarize(str(path), steps=2)
    assert s["devices"] == ["/device:GPU:0"] and s["kernels"] == 5 and s["copies"] == 1
    assert s["kernels_per_step"] == 2.5 and s["kernel_us"] == 9.5 and s["span_us"] == 11
    assert (
        abs(s["busy"] - 8 / 11) < 1e-12 and s["us_per_step"] == 5.5
    )  # overlap counted once
    assert [k["name"] for k in s["top"]] == ["fusion_a", "cusolver", "fusion_b"]
    assert s["top"][0] == dict(
        name="fusion_a", count=2, per_step=1, total_us=6, mean_us=3
    )
    assert "5 kernels (2.5 per step)" in profiling.format_summary(s)
    with pytest.raises(ValueError, match="steps"):
        profiling.summarize(str(path), steps=0)

    # with the program's HLO: fusion_a moves 3e6 bytes a launch in 3 us, 1 TB/s; cusolver is
    # not in this HLO, so 6 of the 9.5 us of kernel time are found
    hlo = (
        "  %fusion_a = f32[500000]{0} fusion(f32[250000]{0} %p), kind=kLoop, calls=%f\n"
    )
    s = profiling.summarize(str(path), steps=2, hlo=hlo)
    assert s["top"][0]["bytes"] == 3e6 and s["top"][0]["bytes_per_s"] == pytest.approx(
        1e12
    )
    assert "bytes" not in s["top"][1]
    assert s["hlo"]["bytes_per_step"] == 3e6 and s["hlo"]["found"] == pytest.approx(
        6 / 9.5
    )
    assert "1.00 TB/s" in profiling.format_summary(s)


def test_kernel_bytes_from_optimised_hlo():
    """Operands and result of each top-level kernel, keyed by its name in a trace; an in-place
    update moves only what it writes; instructions inside a fusion are not kernels."""
    hlo = """
%fused_computation.3 (param_0: f32[8,4]) -> f32[8,4] {
  %param_0 = f32[8,4]{1,0} parameter(0)
  ROOT %add.1 = f32[8,4]{1,0} add(f32[8,4]{1,0} %param_0, f32[8,4]{1,0} %param_0)
}
ENTRY %main (p: f32[8,4], q: s32[]) -> f32[8,4] {
  %loop_add_fusion.1 = f32[8,4]{1,0} fusion(f32[8,4]{1,0} %p), kind=kLoop, calls=%fused_computation.3
  %copy.2 = f32[8,4]{0,1} copy(f32[8,4]{1,0} %loop_add_fusion.1)
  %custom-call.7 = (f32[8,4]{1,0}, s8[64]{0}) custom-call(f32[8,4]{1,0} %copy.2), custom_call_target="x"
  ROOT %loop_dynamic_update_slice_fusion = f32[8,4]{1,0} fusion(f32[8,4]{1,0} %p, f32[1,4]{1,0} %u, s32[] %q), kind=kLoop, calls=%f
}
"""
    kernels = profiling.kernels_of(hlo)
    assert {name: k["bytes"] for name, k in kernels.items()} == {
        "loop_add_fusion_1": 256.0,
        "copy_2": 256.0,
        "custom_call_7": 128.0 + 128.0 + 64.0,
        "loop_dynamic_update_slice_fusion": 2.0 * (16 + 4),
    }
    assert kernels["copy_2"] == dict(bytes=256.0, op="", stage="outside")


@pytest.mark.parametrize(
    "op_name, stage",
    [
        (
            "jit(f)/vmap()/while/body/closed_call/checkpoint/fwd_position/vmap()/add",
            "fwd_position",
        ),
        ("jit(f)/vmap()/while/body/closed_call/checkpoint/mul", "step"),
        (
            "jit(f)/vmap()/while/body/closed_call/checkpoint/fwd_velocity/jit(_take)/gather",
            "fwd_velocity",
        ),
        ("jit(f)/vmap()/while/body/jit(_take)/gather", "step"),
        ("checkpoint/fwd_acceleration/vmap()/add", "fwd_acceleration"),
        ("jit(f)/vmap()/concatenate", "outside"),
    ],
)
def test_stage_of_an_op(op_name, stage):
    hlo = f'  %fusion.1 = f32[4]{{0}} fusion(f32[4]{{0}} %p), kind=kLoop, metadata={{op_name="{op_name}"}}\n'
    assert profiling.kernels_of(hlo)["fusion_1"]["stage"] == stage


def test_kinds_and_cuda_graphs(tmp_path):
    """Kernels grouped by what they do, and by the CUDA graph (command buffer) launching them."""
    meta = [
        {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/device:GPU:0"}}
    ]
    event = lambda t, d, n, graph=None, launch=None: {
        "ph": "X",
        "pid": 2,
        "tid": 7,
        "ts": t,
        "dur": d,
        "name": n,
        "args": {}
        if graph is None
        else {"cuda_graph_id": graph, "correlation_id": launch},
    }
    events = [  # two steps; graph "5" once a step (three kernels, a copy), graph "9" once
        event(0, 2, "loop_dynamic_update_slice_fusion_3", "5", "a"),
        event(2, 1, "loop_dynamic_update_slice_fusion_4", "5", "a"),
        event(3, 1, "memcpy32_post", "5", "a"),
        event(4, 4, "input_scatter_fusion_19", "5", "a"),
        event(10, 2, "loop_dynamic_update_slice_fusion_3", "5", "b"),
        event(12, 1, "loop_dynamic_update_slice_fusion_4", "5", "b"),
        event(13, 1, "memcpy32_post", "5", "b"),
        event(14, 4, "input_scatter_fusion_19", "5", "b"),
        event(18, 5, "loop_add_gather_fusion_1.2", "9", "c"),
        event(24, 0.5, "memcpy32_post"),
    ]
    path = tmp_path / "perfetto_trace.json.gz"
    _write_trace(path, meta + events)
    s = profiling.summarize(str(path), steps=2)
    assert s["kinds"] == [
        dict(kind="scatter", per_step=1, us_per_step=4),
        dict(kind="dynamic-update-slice", per_step=2, us_per_step=3),
        dict(kind="add_gather", per_step=0.5, us_per_step=2.5),
        dict(kind="copy", per_step=1.5, us_per_step=1.25),
    ]
    assert s["graphs"] == [
        dict(
            graph="5",
            launches_per_step=1,
            kernels_per_launch=3,
            copies_per_launch=1,
            span_us_per_launch=8,  # 0..8 and 10..18
            us_per_step=8,
        ),
        dict(
            graph="9",
            launches_per_step=0.5,
            kernels_per_launch=1,
            copies_per_launch=0,
            span_us_per_launch=5,
            us_per_step=2.5,
        ),
    ]
    text = profiling.format_summary(s)
    assert "dynamic-update-slice 2.0/step 3.0 us/step" in text
    assert "graph 5: 1.00 launches/step, each 3 kernels + 1 copies in 8.0 us" in text
    assert profiling.kernel_kind("wrapped_transpose_1") == "transpose"
    assert profiling.kernel_kind("cusolver_potrf") == "cusolver_potrf"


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


def _matvec_loop(unroll):
    def run(w, x):
        step = lambda c, _: (jnp.tanh(w @ c), None)
        return jax.lax.scan(step, x, None, length=10, unroll=unroll)[0]

    return jax.jit(run)


def test_step_cost_counts_one_step_of_a_loop():
    """One step reads the matrix and moves the vector through the product and the tanh: XLA's
    count of the loop body, not of the ten steps, and within the whole program's bytes."""
    w, x = jnp.ones((100, 100)), jnp.ones(100)
    cost = profiling.step_cost(_matvec_loop, (w, x))
    assert w.nbytes <= cost["bytes_per_step"] <= cost["program_bytes"] < 2 * w.nbytes
    assert cost["flops_per_step"] == pytest.approx(2 * w.size, rel=0.1)


def test_traffic_against_bandwidth():
    cost = dict(bytes_per_step=2e9, flops_per_step=4e8, program_bytes=2.1e9)
    t = profiling.traffic(cost, us_per_step=1000.0, bandwidth=4e12, batch=1000)
    assert t["bytes_per_configuration_step"] == 2e6
    assert t["achieved"] == pytest.approx(2e12) and t["share"] == pytest.approx(0.5)
    assert "share" not in profiling.traffic(
        cost, 0.0, 4e12, 1000
    )  # no device time known
    s = dict(
        kernels=0, kernels_per_step=0.0, us_per_step=0.0, busy=0.0, top=[], traffic=t
    )
    assert "50% of the 4.00 TB/s" in profiling.format_summary(s)


def test_copy_bandwidth_is_a_rate():
    assert 1e8 < profiling.copy_bandwidth(1 << 22, reps=2) < 1e14


@pytest.mark.slow
def test_profile_rows_of_the_benchmark(tmp_path):
    """The suite's profile part end to end: both programs traced at their own batches, each
    with its step's traffic, which the gradient's many stored residuals make the larger."""
    from bioimp.bench import _workload, profiles

    model, params = _workload.reference()
    fwd, grad = (
        r.as_dict()
        for r in profiles.profile_rows(
            model, params, 2, 20, str(tmp_path), forward_batch=4
        )
    )
    assert (fwd["mode"], fwd["batch"], grad["mode"], grad["batch"]) == (
        "profile-forward",
        4,
        "profile-gradient",
        2,
    )
    for row in (fwd, grad):
        t = row["profile"]["traffic"]
        assert 0 < t["bytes_per_step"] <= t["program_bytes"]
        assert os.path.getsize(row["hlo"]) > 0 and "hlo" in row["profile"]
    per = lambda r: r["profile"]["traffic"]["bytes_per_configuration_step"]
    assert per(grad) > per(fwd)
