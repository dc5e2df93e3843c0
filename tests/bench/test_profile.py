"""The profile summary: kernel kinds, HLO source names and per-call sums."""

import jax
import jax.numpy as jnp
import optax
import pytest

from psi0_jax.bench import profile
from psi0_jax.configs import registry
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.state import create_train_state
from psi0_jax.system1.step import make_train_step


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


def test_command_buffer_kernels_are_attributed_by_their_own_names():
    # Inside a command buffer every kernel reports the buffer as its hlo_op; the fusion's kernel
    # name still leads back to its instruction, its source and its scope.
    events = [("loop_add_fusion_3", "command_buffer_7", 2e-3),
              ("nvjet_tst_128x64", "command_buffer_7", 5e-3),
              ("input_reduce_fusion", "command_buffer_7", 1e-3)]
    hlo = ('  %loop_add_fusion.3 = f32[4]{0} fusion(), '
           'metadata={op_name="jit(step)/optimizer/add"}\n'
           '  %input_reduce_fusion = f32[] fusion(), '
           'metadata={op_name="jit(step)/transpose(jvp(flow_loss))/reduce_sum"}\n')
    summary = profile.summarize_events(events, wall_s=10e-3, calls=1, hlo_text=hlo)
    ops = {op["hlo_op"]: op for op in summary["top_ops"]}
    assert set(ops) == {"loop_add_fusion.3", "nvjet_tst_128x64", "input_reduce_fusion"}
    assert ops["loop_add_fusion.3"]["source"] == "jit(step)/optimizer/add"
    assert summary["by_scope_s_per_call"] == pytest.approx(
        {"optimizer": 2e-3, "transpose(jvp(flow_loss))": 1e-3, "(none)": 5e-3})


@pytest.mark.parametrize("source, scope", [
    ("jit(step)/optimizer/mul", "optimizer"),
    ("jit(step)/jit(main)/transpose(jvp(flow_loss))/MMDiT/dot_general", "transpose(jvp(flow_loss))"),
    ("jit(step)/mul", "(none)"),
    ("", "(none)"),
])
def test_scope_of(source, scope):
    assert profile.scope_of(source) == scope


def test_train_step_parts_carry_their_scopes():
    # The profile's split of a train step rests on these names reaching the compiled HLO.
    config = registry.get_train_config("debug")
    expert = ActionExpert(config.model, config.flow)
    optimizer = optax.adamw(1e-3)
    state = jax.eval_shape(lambda k: create_train_state(expert.init(k, 4, 3), optimizer),
                           jax.random.key(0))
    model = config.model
    batch = {"context_tokens": jnp.zeros((2, 3, model.context_dim)),
             "context_mask": jnp.ones((2, 3), bool), "proprio": jnp.zeros((2, model.proprio_dim)),
             "actions": jnp.zeros((2, 4, model.action_dim)),
             "action_mask": jnp.ones((2, model.action_dim), bool)}
    step = make_train_step(expert, optimizer, ema_decay=0.99)
    hlo = jax.jit(step).lower(state, batch, jax.random.key(1)).compile().as_text()
    scopes = {profile.scope_of(source) for source in profile.op_names(hlo).values()}
    assert {"jvp(flow_loss)", "transpose(jvp(flow_loss))", "grad_norm", "optimizer", "ema",
            "guard", "metrics"} <= scopes


def test_profile_calls_traces_a_jitted_function(tmp_path):
    f = jax.jit(lambda x: jnp.tanh(x @ x).sum())
    x = jnp.ones((64, 64))
    summary = profile.profile_calls(lambda: f(x), str(tmp_path), calls=3)
    assert summary["calls"] == 3 and summary["device_s_per_call"] > 0


def test_missing_trace_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=str(tmp_path)):
        profile.device_events(str(tmp_path))
