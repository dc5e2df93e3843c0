"""System-1 as one object: the MM-DiT velocity network paired with flow matching.

Training, evaluation and the closed-loop pipeline all go through `loss` and `sample`, so the
time convention (tau = 0 noise, tau = 1 clean) lives in `flow.py` alone.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from psi0_jax.configs.system1 import FlowConfig, MMDiTConfig
from psi0_jax.data.loader import CONTEXT_POSITIONS_KEY, HAND_POSITIONS_KEY
from psi0_jax.system1 import flow
from psi0_jax.system1.mmdit import (
    MMDiT,
    init_params,
    pair_stream_params,
    token_modulations,
    unstack_block_params,
)

Params = Any
# What System-1 sees: System-2 feature tokens plus proprioception (normalised, padded).
Observation = dict[str, Array]  # context_tokens [b n c], context_mask [b n], proprio [b p]
# With `model.rope_3d` an observation also holds the 3D positions its attention rotates by:
# each context token's [b, n, 3] (points3d's; 0 on its words) and both hands' [b, 2, 3]
# (left, right; `envs.g1.hand_kinematics` of the raw arm joints), in the torso link's frame,
# under CONTEXT_POSITIONS_KEY and HAND_POSITIONS_KEY, as training batches carry them.

# Batch key of the per-action-token loss weight [b, h] (psi0_jax.data.loader sends it).
ACTION_WEIGHT_KEY = "action_weight"


@dataclasses.dataclass(frozen=True)
class ActionExpert:
    model_config: MMDiTConfig
    flow_config: FlowConfig
    # The params this expert is applied to are in the paired-streams layout
    # (`sampling_layout` sets it; `pair_stream_params` converts).
    paired_streams: bool = False

    @property
    def network(self) -> MMDiT:
        return MMDiT(self.model_config)

    def init(self, key: jax.Array, chunk_len: int, num_context_tokens: int) -> Params:
        return init_params(self.model_config, key, chunk_len, num_context_tokens)

    def _velocity(self, params: Params, observation: Observation,
                  noisy_actions: Float[Array, "b h a"], flow_time: flow.FlowTime,
                  modulations: Any = None) -> Float[Array, "b h a"]:
        return self.network.apply(
            {"params": params},
            observation["context_tokens"],
            observation["context_mask"],
            observation["proprio"],
            noisy_actions,
            flow_time,
            modulations=modulations,
            paired_streams=self.paired_streams,
            **self._positions(observation),
        )

    def _positions(self, observation: Observation) -> dict[str, Array | None]:
        """The 3D positions a rope_3d network reads (the network names any that is missing);
        nothing for another, which would refuse them."""
        if not self.model_config.rope_3d:
            return {}
        return {"context_positions": observation.get(CONTEXT_POSITIONS_KEY),
                "hand_positions": observation.get(HAND_POSITIONS_KEY)}

    def velocity_fn(self, params: Params, observation: Observation) -> flow.VelocityFn:
        def velocity(noisy_actions: Float[Array, "b h a"], flow_time: flow.FlowTime):
            return self._velocity(params, observation, noisy_actions, flow_time)

        return velocity

    def modulation_table(self, params: Params, flow_times: Float[Array, " k"]) -> Any:
        """Every adaLN vector the network computes from flow time, for each of `flow_times`
        (leading axis k): what `MMDiT` takes as `modulations`."""
        return self.network.apply({"params": params}, None, None, None, None, flow_times,
                                  modulations_only=True, paired_streams=self.paired_streams)

    def hoisted_velocity_fn(self, params: Params, observation: Observation,
                            num_steps: int | Array, clean_prefix: bool = False
                            ) -> flow.VelocityFn:
        """`velocity_fn` for an N-step Euler sampler, with the time conditioning hoisted.

        Flow time reaches the network only through adaLN, and a sampler visits the known
        times tau_i = i / N. Their modulation vectors are computed once, before the loop, for
        every i < max_sample_steps (the step count may be traced), and each step looks its own
        up; the modulation weights, about a third of the parameters, are then read once per
        chunk instead of once per step. The same velocity as `velocity_fn` at those times, for
        samplers that give every batch row the same tau (as `flow.sample_actions` does).

        With `clean_prefix` the table has one row more, tau = 1, computed in the same pass,
        and the field takes per-token time [b, h] whose tokens are either at the step's tau
        or at 1 (`flow.sample_actions_with_prefix`): the prefix tokens then cost an
        elementwise select per step (`mmdit.token_modulations`), nothing more.
        """
        max_steps = self.flow_config.max_sample_steps
        steps = jnp.clip(jnp.asarray(num_steps, jnp.int32), 1, max_steps).astype(
            flow.FLOW_TIME_DTYPE)
        times = jnp.arange(max_steps, dtype=flow.FLOW_TIME_DTYPE) / steps
        if clean_prefix:
            times = jnp.concatenate([times, jnp.ones((1,), flow.FLOW_TIME_DTYPE)])
        table = self.modulation_table(params, times)

        def step_rows(step_time: Float[Array, ""], batch: int) -> Any:
            index = jnp.clip(jnp.round(step_time * steps).astype(jnp.int32), 0, max_steps - 1)
            return jax.tree.map(
                lambda rows: jnp.broadcast_to(rows[index], (batch, *rows.shape[1:])), table)

        def velocity(noisy_actions: Float[Array, "b h a"], flow_time: flow.FlowTime):
            batch = noisy_actions.shape[0]
            if flow_time.ndim == 1:
                modulations = step_rows(flow_time[0], batch)
            else:
                if not clean_prefix:
                    raise ValueError("per-token flow time needs the tau = 1 row: build the "
                                     "field with clean_prefix=True")
                # The last token is never in the prefix: its time is the step's.
                clean_rows = jax.tree.map(lambda rows: rows[max_steps:], table)
                modulations = token_modulations(step_rows(flow_time[0, -1], batch), clean_rows,
                                                flow_time >= 1.0)
            return self._velocity(params, observation, noisy_actions, flow_time, modulations)

        return velocity

    def unrolled(self, params: Params) -> tuple[ActionExpert, Params]:
        """This expert without `scan_layers`, and `params` in its layout: the same function.

        Sampling runs the blocks unrolled: inside the Euler loop, a scan over stacked weights
        would slice every layer's weights out of the stack at every step, and unstacking once
        per chunk, before the loop, costs one copy of the weights instead.
        """
        if not self.model_config.scan_layers:
            return self, params
        config = dataclasses.replace(self.model_config, scan_layers=False, unroll_stacked=False)
        return (dataclasses.replace(self, model_config=config),
                unstack_block_params(params, config.depth))

    def sampling_layout(self, params: Params) -> tuple[ActionExpert, Params]:
        """The expert and params `sample` runs: blocks unrolled (`unrolled`) and, with
        `paired_stream_sampling`, the streams paired. Converting is one copy of the weights;
        `sample` does it per chunk, so a caller that samples often converts once, up front,
        and passes the result (already converted params are returned as they are)."""
        if self.paired_streams:
            return self, params
        expert, params = self.unrolled(params)
        if not self.model_config.paired_stream_sampling:
            return expert, params
        return (dataclasses.replace(expert, paired_streams=True),
                pair_stream_params(params, self.model_config.depth))

    def loss(
        self, params: Params, batch: dict[str, Array], key: jax.Array
    ) -> tuple[Float[Array, ""], dict[str, Array]]:
        """Flow-matching loss of one batch (keys as produced by `psi0_jax.data.loader`).

        A batch without `action_weight` (built by hand) weighs every action token 1.

        With `unroll_stacked` the stacked weights are sliced apart inside the loss, so the
        gradient comes back stacked, in the layout the optimizer holds."""
        expert = self
        if self.model_config.unroll_stacked:
            expert, params = self.unrolled(params)
        return flow.flow_matching_loss(
            expert.velocity_fn(params, batch), batch["actions"], batch["action_mask"], key,
            expert.flow_config, frame_weight=batch.get(ACTION_WEIGHT_KEY),
        )

    def sample(
        self,
        params: Params,
        observation: Observation,
        key: jax.Array,
        chunk_len: int,
        num_steps: int | Array | None = None,
        prefix: Float[Array, "b h a"] | None = None,
        prefix_weights: Float[Array, " h"] | Float[Array, "b h"] | None = None,
        max_guidance_weight: float | None = None,
        prefix_len: Int[Array, " b"] | None = None,
    ) -> Float[Array, "b h a"]:
        """An action chunk in normalised units; padded dims carry no meaning.

        With `prefix` (a chunk in the same units and width) and `prefix_weights` (per row, 1:
        reproduce the prefix row, 0: free), the chunk is inpainted towards the prefix
        (`flow.sample_actions_inpainted`, real-time chunking); the noise drawn from `key` is
        the same as without, and all-zero weights give the plain sample. With
        `max_guidance_weight` the pull is RTC's exact guidance instead, a vector-Jacobian
        product through the network per step capped at that weight
        (`flow.sample_actions_guided`). With `prefix` and `prefix_len` (per example, traced)
        instead, the first `prefix_len` rows are given to the model clean at tau = 1 and kept,
        and the rest is sampled conditioned on them (`flow.sample_actions_with_prefix`), as a
        model trained with `flow.training_rtc` expects; no guidance.
        """
        batch = observation["proprio"].shape[0]
        steps = self.flow_config.num_sample_steps if num_steps is None else num_steps
        expert, params = self.sampling_layout(params)
        return flow.sample_actions_from_key(
            expert.hoisted_velocity_fn(params, observation, steps,
                                       clean_prefix=prefix_len is not None),
            key,
            (batch, chunk_len, self.model_config.action_dim),
            steps,
            self.flow_config.max_sample_steps,
            prefix=prefix,
            prefix_weights=prefix_weights,
            max_guidance_weight=max_guidance_weight,
            prefix_len=prefix_len,
        )


def masked_mse(
    predicted: Float[Array, "b h a"], target: Float[Array, "b h a"], action_mask: Bool[Array, "b a"]
) -> Float[Array, ""]:
    """Mean squared error over the real (unpadded) action dims."""
    weight = action_mask[:, None, :].astype(predicted.dtype)
    total = jax.numpy.sum(weight * (predicted - target) ** 2)
    return total / jax.numpy.maximum(jax.numpy.sum(weight) * predicted.shape[1], 1.0)
