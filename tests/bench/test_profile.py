"""The profile summary: kernel kinds, HLO source names and per-call sums."""

import jax
import jax.numpy as jnp
import pytest

from psi0_jax.bench import profile


@pytest.mark.parametrize("name, kind", [
    ("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n", "matmul"),
    ("nvjet_tst_128x64_64x8_1x1_v_bz_TNT", "matmul"),
    ("cudnn_generated_fort_native_sdpa_sm90_knob_7", "attention"),
    ("loop_add_fusion_3", "fusion"),
    ("input_reduce_fusion_12", "fusion"),
    ("memcpy32_post", "other"),
])
def test_kernel_kinds(name, kind):
    assert profile.kernel_kind(name) == kind


def test_summary_sums_per_call_and_names_sources():
    events = [("gemm_a", "dot.1", 3e-3), ("loop_fusion", "fusion.2", 1e-3),
              ("gemm_a", "dot.1", 3e-3), ("loop_fusion", "fusion.2", 1e-3)]
    hlo = ('  %dot.1 = bf16[4,4]{1,0} custom-call(), metadata={op_name="jit(f)/mlp/dot_general"}\n'
           '  %fusion.2 = f32[4]{0} fusion(), metadata={op_name="jit(f)/norm/mul"}\n')
    summary = profile.summarize_events(events, wall_s=10e-3, calls=2, hlo_text=hlo)
    assert summary["device_s_per_call"] == pytest.approx(4e-3)
    assert summary["busy_fraction"] == pytest.approx(0.8)
    assert summary["by_kind_share"] == pytest.approx({"matmul": 0.75, "fusion": 0.25})
    top = summary["top_ops"][0]
    assert (top["hlo_op"], top["source"], top["launches_per_call"]) == (
        "dot.1", "jit(f)/mlp/dot_general", 1.0)


def test_profile_calls_traces_a_jitted_function(tmp_path):
    f = jax.jit(lambda x: jnp.tanh(x @ x).sum())
    x = jnp.ones((64, 64))
    summary = profile.profile_calls(lambda: f(x), str(tmp_path), calls=3)
    assert summary["calls"] == 3 and summary["device_s_per_call"] > 0


def test_missing_trace_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        profile.device_events(str(tmp_path))
