"""The three tiers in one jitted closed loop on a loco-manipulation task (reach or push: any
`envs.tasks.LocoManipulationTask`).

Per 30 Hz control step, inside one compiled program:

1. System-2, at every new chunk: the episode's context tokens from the chosen feature source
   (`pipeline.context`: "text", "oracle", "qwen3_vl" or "points3d"; default what the checkpoint
   was trained on) through its jittable `encode(params, images, token_ids, scene)`. Instructions are
   strings, which never enter JAX, so they are tokenized once on the host into a table
   [num_instructions, L] that the program indexes by `info["instruction_id"]`. "oracle" also
   reads the task's scene state (`task.scene_state(obs)`: target and object positions),
   normalised with the checkpoint's scene statistics; "qwen3_vl" reads the head camera's frame,
   ray-cast (`envs.camera`) from the current physics state of every world, and "points3d" that
   frame's z-depth as well, from the same cast (with the camera's visual randomisation, both
   from each episode's one draw of colours, light and mount, made at reset and carried in the
   scan, plus the request's own sensor noise: shake and pixel noise, and for the depth its
   noise and dropout). The context is
   computed on the steps where the executor requests a chunk (every executor requests chunk k
   at step k * replan_every), under a `cond` of its own, and carried in the scan: a blind source
   renders nothing, and no source runs between requests.
2. System-1: the task's g1_36 proprioception, normalised with the checkpoint's state statistics
   and zero-padded to the model's proprio width, with the carried context, is the observation.
   A System-1 trained with `model.rope_3d` also reads the context tokens' 3D positions (points3d
   gives them with its tokens, `encode_points`) and both hands' positions, computed from the
   state's raw arm joints by the same forward kinematics the loader applied to the training
   frames (`envs.g1.hand_kinematics`, with the task model's chain).
   The chunk executor decides whether to sample a new chunk (`ActionExpert.sample`) and which
   row to send; the row is un-normalised with the action statistics to physical g1_36.
3. The task step: the 28 upper-body targets go to the PD actuators; the 8 commands go to the
   lower-body policy (System-0, or the task's scripted stance), whose 15 targets drive legs and
   waist at 50 Hz inside the step.

`Pipeline.rollout(key, num_episodes, num_steps)` is a `lax.scan` over steps of a step that is
vmapped over episodes (the task step, and the per-episode System-1 sample). Written as a scan of
batched steps rather than `vmap` of a per-episode scan, which compiles to the same program, so
that the step counter is visibly shared by all episodes: the executor's replan `cond` is then a
real branch and System-1 is not evaluated on steps that do not replan. Each episode draws its
reset and its sampling noise from its own key, so episode i is the same whatever `num_episodes`.
No auto-reset: each world plays exactly one episode; success and falls are latched by the task.

Several lower bodies in one program: `Pipeline(..., lower_bodies=(system0, None))` runs every
episode once per lower-body controller (None: the task's own, its scripted stance), as blocks of
worlds of one rollout that share their episodes' keys, so each controller meets the same resets
and the same sampling noise; `rollout_each` returns one record per controller. One compile then
serves the whole comparison, which on a CPU is most of an evaluation's time.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from jaxtyping import Array, Float, Int, Key, UInt8

from psi0_jax.data.layouts import G1_36
from psi0_jax.data.loader import CONTEXT_POSITIONS_KEY, HAND_POSITIONS_KEY
from psi0_jax.data.normalize import normalize, unnormalize
from psi0_jax.envs.base import State
from psi0_jax.envs.camera import (
    VISUAL_KEY_SALT,
    VisualParams,
    camera_id,
    make_camera_renderer,
)
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.hand_kinematics import HandKinematics, hand_positions_of_g1_36
from psi0_jax.envs.tasks.common import LocoManipulationTask, LowerBodyPolicy
from psi0_jax.pipeline.context import (
    LoopSystem2,
    check_context_width,
    make_loop_system2,
    trained_choice,
)
from psi0_jax.pipeline.executors import ChunkExecutor
from psi0_jax.pipeline.latency import LatencyConfig, draw_delay_steps, max_delay_steps, num_chunks
from psi0_jax.system1.inference import LoadedExpert
from psi0_jax.system2.features import ContextBatch
from psi0_jax.system2.points3d import CameraMount, Points3DBatch

REQUIRED_LAYOUT = G1_36.name  # the task's action vector; System-1 must speak it
LATENCY_KEY_SALT = 0x1A7E  # folded into an episode's key for its simulated inference delays
# Records of each lower-body block's episode 0 only ([B, ...] in the program's output).
PER_BLOCK_RECORDS = ("episode0_qpos", "episode0_frames")


class PipelineError(ValueError):
    """The tiers handed to `Pipeline` do not fit together."""


def check_system1_fits(system1: LoadedExpert, task: LocoManipulationTask) -> None:
    """Refuse a System-1 whose action layout, statistics or feature widths are not the task's."""
    layout = system1.layout.name
    if layout != REQUIRED_LAYOUT:
        raise PipelineError(
            f"System-1 checkpoint was trained on action layout {layout!r}; the closed loop "
            f"drives the G1 in {REQUIRED_LAYOUT!r} (post-train it on joint-space data first)")
    if task.action_size != system1.layout.dim:
        raise PipelineError(f"task actions have {task.action_size} dims, System-1's layout "
                            f"{layout!r} has {system1.layout.dim}")
    for name, stats in (("state", system1.state_stats), ("action", system1.action_stats)):
        if stats.dim != G1_36.dim:
            raise PipelineError(f"System-1 {name} statistics have {stats.dim} dims, "
                                f"expected {G1_36.dim} ({REQUIRED_LAYOUT})")
    model = system1.expert.model_config
    if model.proprio_dim < G1_36.dim or model.action_dim < G1_36.dim:
        raise PipelineError(f"System-1 model widths (proprio {model.proprio_dim}, action "
                            f"{model.action_dim}) cannot hold the {G1_36.dim}-dim g1_36 vectors")
    if system1.features is not None and system1.features.feature_dim != model.context_dim:
        raise PipelineError(f"feature source gives {system1.features.feature_dim}-dim tokens, "
                            f"the model reads {model.context_dim}")
    if system1.scene is not None and system1.scene.scene_dim != task.scene_dim:
        raise PipelineError(
            f"System-1 was trained with a {system1.scene.scene_dim}-dim scene state, the task "
            f"{type(task).__name__} gives {task.scene_dim} ({', '.join(task.scene_state_names)})"
            "; it was trained on another task's demonstrations")


def check_positions_source(system1: LoadedExpert, system2: LoopSystem2) -> None:
    """A System-1 trained with `model.rope_3d` needs a System-2 that places its tokens in 3D."""
    if system1.expert.model_config.rope_3d and not hasattr(system2.source, "encode_points"):
        raise PipelineError(
            f"System-1 was trained with model.rope_3d, which rotates attention by the 3D "
            f"positions of the context tokens, but System-2 {system2.choice!r} gives none: "
            f"run it with --system2 points3d (what data.feature_source points3d trained on)")


def rope_3d_inputs(kinematics: HandKinematics, states: Float[Array, "b 36"],
                   context: Points3DBatch) -> dict[str, Array]:
    """What a rope_3d System-1 reads beyond tokens and proprio: the context's positions and
    both hands' from the raw g1_36 states (torso link frame, as in training)."""
    return {CONTEXT_POSITIONS_KEY: context.positions.astype(jnp.float32),
            HAND_POSITIONS_KEY: hand_positions_of_g1_36(kinematics, states)}


def check_camera_mount(system2: LoopSystem2, task: LocoManipulationTask) -> None:
    """A source that places its points through a fixed camera mount (points3d) must see the
    task's head camera where that mount says it is: training data and rollout then give the
    same points for the same depth."""
    mount = getattr(system2.source, "mount", None)
    if mount is None or system2.camera is None:
        return
    body = task.mj_model.cam_bodyid[camera_id(task.mj_model, c.HEAD_CAMERA)]
    body_name = mujoco.mj_id2name(task.mj_model, mujoco.mjtObj.mjOBJ_BODY, int(body))
    if body_name != c.TORSO_BODY:
        raise PipelineError(f"System-2 {system2.choice!r} places points through the head "
                            f"camera's mount on {c.TORSO_BODY!r}; the task's camera rides on "
                            f"{body_name!r}")
    differs = mount.differs_from(CameraMount.from_model(task.mj_model, c.HEAD_CAMERA))
    if differs:
        raise PipelineError(f"System-2 {system2.choice!r} assumes the default head camera mount "
                            f"(configs.camera.HeadCameraConfig); the task's head camera has "
                            f"{differs}: build the task with the default head_camera")


class Pipeline:
    """System-2 features -> System-1 chunks (through `executor`) -> task with System-0 legs.

    `system2` is the context source (`context.make_loop_system2`); None builds the one the
    checkpoint was trained on (`context.trained_choice`). `lower_bodies` are the lower-body
    controllers to run, one block of episodes each (module doc); None keeps the task's own (its
    scripted stance unless it was built with a System-0). Other controllers rebuild the task
    around them, sharing its MuJoCo model.
    """

    def __init__(self, task: LocoManipulationTask, system1: LoadedExpert, executor: ChunkExecutor,
                 lower_bodies: Sequence[LowerBodyPolicy | None] = (None,),
                 num_sample_steps: int | None = None, latency: LatencyConfig | None = None,
                 system2: LoopSystem2 | None = None):
        check_system1_fits(system1, task)
        if system2 is None:
            system2 = make_loop_system2(trained_choice(system1), system1, task.instructions)
        check_context_width(system1, system2.source, system2.choice)
        check_positions_source(system1, system2)
        if system2.token_ids.shape[0] != len(task.instructions):
            raise PipelineError(f"System-2 tokenized {system2.token_ids.shape[0]} instructions, "
                                f"the task draws from {len(task.instructions)}")
        if system2.scene_stats is not None and system2.scene_stats.dim != task.scene_dim:
            raise PipelineError(f"System-2 {system2.choice!r} normalises a "
                                f"{system2.scene_stats.dim}-dim scene state, the task "
                                f"{type(task).__name__} gives {task.scene_dim}")
        # System-2 runs on the steps that request a chunk, k * replan_every for every executor.
        replan_every = getattr(executor, "replan_every", None)
        if replan_every is None:
            raise PipelineError(f"{type(executor).__name__} has no replan_every; System-2 runs "
                                "when a chunk is requested, every replan_every steps")
        self.latency = latency
        if latency is not None:
            latency.validate()
            executor.validate(system1.chunk_len,
                              max_delay_steps(latency, float(task.dt), replan_every))
        else:
            executor.validate(system1.chunk_len)
        lower_bodies = tuple(lower_bodies)
        if not lower_bodies:
            raise PipelineError("lower_bodies is empty: give at least one controller (None for "
                                "the task's own)")
        if len(lower_bodies) == 1 and lower_bodies[0] is not None:
            task = task.with_lower_body_policy(lower_bodies[0])
        elif len(lower_bodies) > 1:
            own = task.lower_body_policy
            task = task.with_lower_body_policies([own if p is None else p for p in lower_bodies])
        self.task = task
        self.num_lower_bodies = len(lower_bodies)
        self.system1 = system1
        self.executor = executor
        self.num_sample_steps = int(system1.config.flow.num_sample_steps
                                    if num_sample_steps is None else num_sample_steps)
        self.system2 = system2
        # Built on the host once: the scene of geoms to cast against, the camera resolved.
        self._render = (None if system2.camera is None else
                        make_camera_renderer(task.mj_model, system2.camera, c.HEAD_CAMERA))
        check_camera_mount(system2, task)
        self._normalization = system1.config.data.normalization
        self._rope_3d = system1.expert.model_config.rope_3d
        self._hand_kinematics = (HandKinematics.from_model(task.mj_model) if self._rope_3d
                                 else None)
        self._jitted_rollout = jax.jit(self._rollout, static_argnames=("num_episodes",
                                                                        "num_steps"))

    @property
    def control_dt(self) -> float:
        return float(self.task.dt)

    # ------------------------------------------------------------------ System-2 context
    @property
    def visually_randomized(self) -> bool:
        """Whether the camera System-2 reads draws visual randomisation (`camera.randomization`)."""
        return self._render is not None and self._render.randomized

    def draw_visual_params(self, keys: Key[Array, " b"]) -> VisualParams:
        """Each world's per-episode visual randomisation, one key per world (at reset)."""
        if self._render is None:
            raise PipelineError(f"System-2 {self.system2.choice!r} is blind; it has no camera")
        return jax.vmap(self._render.draw)(keys)

    def camera_frames(self, data: Any, visual: VisualParams | None = None,
                      frame_keys: Key[Array, " b"] | None = None) -> UInt8[Array, "b h w 3"]:
        """The head camera's RGB frame of every world of `data` (a batch of `mjx.Data`), at the
        source's `image_hw`: rendered at the camera's size, resized here when they differ. With
        visual randomisation, `visual` holds each world's episode draw (`draw_visual_params`)
        and `frame_keys` each world's key for this frame's noise."""
        return self.camera_views(data, depth=False, visual=visual, frame_keys=frame_keys)[0]

    def camera_views(self, data: Any, depth: bool = True, visual: VisualParams | None = None,
                     frame_keys: Key[Array, " b"] | None = None
                     ) -> tuple[UInt8[Array, "b h w 3"], Float[Array, "b h w"] | None]:
        """`camera_frames` and, with `depth`, the same cast's z-depth (metres, 0 = no hit),
        resized to the source's size by nearest pixel, as the loader resizes recorded depth.
        Randomised, both come from one cast of the episode's scene and mount, and the depth
        carries the frame's depth noise and dropout: what a depth sensor would hand points3d."""
        if self._render is None:
            raise PipelineError(f"System-2 {self.system2.choice!r} is blind; it has no camera")
        frames, depths = jax.vmap(lambda d, v, k: self._render(d, v, k)[:2])(data, visual,
                                                                             frame_keys)
        height, width = self.system2.source.image_hw
        if frames.shape[1:3] != (height, width):
            resized = jax.image.resize(frames.astype(jnp.float32),
                                       (frames.shape[0], height, width, 3), "linear")
            frames = jnp.clip(jnp.round(resized), 0, 255).astype(jnp.uint8)
            depths = jax.image.resize(depths, (depths.shape[0], height, width), "nearest")
        return frames, depths if depth else None

    def context(self, system2_params: Any, token_ids: Int[Array, "b l"], data: Any,
                obs: dict[str, Array], visual: VisualParams | None = None,
                frame_keys: Key[Array, " b"] | None = None
                ) -> tuple[ContextBatch, UInt8[Array, "b h w 3"] | None]:
        """System-2 on a batch of worlds: the context tokens of each episode's token ids, its
        camera frame (rendered only for a source that reads images; randomised by `visual` and
        `frame_keys`, `camera_frames`) and, for the oracle, its normalised scene state; with
        the frames System-2 saw (None for a blind source)."""
        system2 = self.system2
        frames, depth = (self.camera_views(data, system2.needs_depth, visual, frame_keys)
                         if system2.needs_images else (None, None))
        scene = None
        if system2.scene_stats is not None:
            scene = normalize(self.task.scene_state(obs), system2.scene_stats,
                              system2.normalization)
        if self._rope_3d:
            # The tokens with their 3D positions (check_positions_source made sure it has them).
            return system2.source.encode_points(system2_params, frames, token_ids, scene,
                                                depth=depth), frames
        if depth is not None:
            return system2.source.encode(system2_params, frames, token_ids, scene,
                                         depth=depth), frames
        return system2.source.encode(system2_params, frames, token_ids, scene), frames

    # ------------------------------------------------------------------ System-1 observation
    def observation(self, obs: dict[str, Array], context: ContextBatch | Points3DBatch
                    ) -> dict[str, Array]:
        """What `ActionExpert.sample` reads, built inside the program from a batch of task
        observations and System-2's context (as `LoadedExpert.observe` does on the host); for
        a rope_3d System-1, with the 3D positions (`rope_3d_inputs`)."""
        proprio_dim = self.system1.expert.model_config.proprio_dim
        state = normalize(obs["state"], self.system1.state_stats, self._normalization)
        proprio = jnp.pad(state, ((0, 0), (0, proprio_dim - G1_36.dim)))
        observation = {"context_tokens": context.tokens.astype(jnp.float32),
                       "context_mask": context.mask, "proprio": proprio}
        if self._rope_3d:
            observation.update(rope_3d_inputs(self._hand_kinematics, obs["state"], context))
        return observation

    def _sample_chunks(self, params: Any, observation: dict[str, Array],
                       keys: Key[Array, " b"], prefix: Float[Array, "b h a"] | None = None,
                       prefix_weights: Float[Array, " h"] | Float[Array, "b h"] | None = None,
                       max_guidance_weight: float | None = None,
                       prefix_len: Int[Array, " b"] | None = None) -> Float[Array, "b h a"]:
        """One chunk per episode, each from its own key (batch 1 inside, vmapped); with
        `prefix` (one per episode) and `prefix_weights` (per row, shared [h] or per episode
        [b, h], as the latency simulator's delays make them), inpainted towards
        the episode's prefix, or with `max_guidance_weight` guided towards it by RTC's exact
        vector-Jacobian product (real-time chunking; `ActionExpert.sample`); with `prefix`
        and `prefix_len` (per episode) conditioned on the episode's first `prefix_len` prefix
        rows held clean, as training-time real-time chunking trained the model."""
        expert, horizon, steps = self.system1.expert, self.system1.chunk_len, self.num_sample_steps

        if prefix is None:
            def one(single_obs, key):
                batched = jax.tree.map(lambda x: x[None], single_obs)
                return expert.sample(params, batched, key, horizon, steps)[0]

            return jax.vmap(one)(observation, keys)

        if prefix_len is not None:
            def one_conditioned(single_obs, key, single_prefix, length):
                batched = jax.tree.map(lambda x: x[None], single_obs)
                return expert.sample(params, batched, key, horizon, steps,
                                     prefix=single_prefix[None], prefix_len=length[None])[0]

            return jax.vmap(one_conditioned)(observation, keys, prefix,
                                             jnp.asarray(prefix_len, jnp.int32))

        def one_inpainted(single_obs, key, single_prefix, weights):
            batched = jax.tree.map(lambda x: x[None], single_obs)
            return expert.sample(params, batched, key, horizon, steps, prefix=single_prefix[None],
                                 prefix_weights=weights,
                                 max_guidance_weight=max_guidance_weight)[0]

        prefix_weights = jnp.asarray(prefix_weights)
        if prefix_weights.ndim == 1:
            prefix_weights = jnp.broadcast_to(prefix_weights, prefix.shape[:2])
        return jax.vmap(one_inpainted)(observation, keys, prefix, prefix_weights)

    def to_physical(self, action_normalised: Float[Array, "b a"]) -> Float[Array, "b 36"]:
        return unnormalize(action_normalised[:, :G1_36.dim], self.system1.action_stats,
                           self._normalization)

    # ------------------------------------------------------------------ rollout
    def _rollout(self, params: Any, system2_params: Any, instruction_token_ids: Int[Array, "I L"],
                 key: Key[Array, ""], delay_steps: Int[Array, "e k"] | None, num_episodes: int,
                 num_steps: int) -> dict[str, Array]:
        task, blocks = self.task, self.num_lower_bodies
        # Block b (worlds b*E .. b*E+E-1) replays the E episodes under lower body b.
        episode_keys = jnp.tile(jax.random.split(key, num_episodes), (blocks, 1))
        num_worlds = blocks * num_episodes
        reset_keys, policy_keys = jax.vmap(lambda k: tuple(jax.random.split(k)))(episode_keys)
        start: State = jax.vmap(task.reset)(reset_keys)
        if blocks > 1:
            lower_body = jnp.repeat(jnp.arange(blocks, dtype=jnp.int32), num_episodes)
            start = start.replace(info={**start.info, "lower_body": lower_body})
        instruction_id = start.info["instruction_id"]
        token_ids = instruction_token_ids[instruction_id]
        delays = None
        if delay_steps is not None:
            # A traced table: one compiled program serves every delay of a sweep.
            delays = jnp.tile(jnp.asarray(delay_steps, jnp.int32), (blocks, 1))
        elif self.latency is not None:
            # A key of its own per episode (folded, so resets and sampling noise are those of a
            # rollout without the simulator), shared by the blocks like the episodes.
            latency_keys = jax.vmap(lambda k: jax.random.fold_in(k, LATENCY_KEY_SALT))(
                episode_keys[:num_episodes])
            delays = jnp.tile(draw_delay_steps(
                latency_keys, self.latency, num_chunks(num_steps, self.executor.replan_every),
                self.control_dt, self.executor.replan_every), (blocks, 1))
        exec_state = self.executor.init(num_worlds, self.system1.chunk_len,
                                        self.system1.expert.model_config.action_dim, delays)
        step_task = jax.vmap(task.step)
        replan_every = self.executor.replan_every
        visual_keys = visual = None
        if self.visually_randomized:
            # A key of its own per episode, shared by the blocks like the episodes; drawn once
            # here and carried, so every chunk request of an episode sees the same scene.
            visual_keys = jax.vmap(lambda k: jax.random.fold_in(k, VISUAL_KEY_SALT))(
                episode_keys)
            visual = self.draw_visual_params(visual_keys)

        def system2(state: State, visual: VisualParams | None, t: Int[Array, ""]
                    ) -> tuple[ContextBatch, UInt8[Array, "k h w 3"] | None]:
            frame_keys = (None if visual_keys is None else
                          jax.vmap(lambda k: jax.random.fold_in(k, t))(visual_keys))
            context, frames = self.context(system2_params, token_ids, state.pipeline_state,
                                           state.obs, visual, frame_keys)
            # Each block's episode 0 alone, for the record of what System-2 saw.
            return context, None if frames is None else frames[::num_episodes]

        def control_step(carry, t):
            state, exec_state, (context, frames), visual = carry
            # System-2 on the later steps that request a chunk (step 0's ran before the scan),
            # under a real branch: t is shared by all worlds.
            context, frames = jax.lax.cond((t > 0) & (t % replan_every == 0),
                                           lambda: system2(state, visual, t),
                                           lambda: (context, frames))

            def sample_fn(prefix=None, prefix_weights=None, max_guidance_weight=None,
                          prefix_len=None):
                # Built here, under the executor's replan `cond`: steps that do not replan
                # never normalise the observation.
                observation = self.observation(state.obs, context)
                # fold_in per step: a replan at step t draws the same noise in every mode.
                keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(policy_keys)
                return self._sample_chunks(params, observation, keys, prefix, prefix_weights,
                                           max_guidance_weight, prefix_len)

            action_normalised, exec_state = self.executor.step(exec_state, t, sample_fn)
            action = self.to_physical(action_normalised)
            after = step_task(state, action)
            record = {
                "states": state.obs["state"],
                "actions": action,
                "actions_normalised": action_normalised[:, :G1_36.dim],
                "success": after.info["success"],
                "fallen": after.info["fallen"],
                "distance": after.metrics["distance"],
                # The goal after the step: it moves in a task like reach_moving.
                "target_world_steps": after.info["target_world"],
                "nonfinite": after.metrics["nonfinite_resets"] > 0,
                "next_states": after.obs["state"],
            }
            # Each block's episode 0 alone (not all worlds'), for the rollout videos.
            per_block = {"qpos": after.pipeline_state.qpos[::num_episodes], "frames": frames}
            return (after, exec_state, (context, frames), visual), (record, per_block)

        steps = jnp.arange(num_steps, dtype=jnp.int32)
        first = system2(start, visual, jnp.int32(0))
        _, (trajectory, per_block) = jax.lax.scan(control_step,
                                                  (start, exec_state, first, visual), steps)
        # Episode-major, like the demo recorder: [B*E, T, ...].
        trajectory = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), trajectory)
        if per_block["frames"] is not None:  # [B, T, h, w, 3]
            trajectory["episode0_frames"] = jnp.swapaxes(per_block["frames"], 0, 1)
        return {
            **trajectory,
            # [B, T + 1, nq]
            "episode0_qpos": jnp.swapaxes(jnp.concatenate(
                [start.pipeline_state.qpos[None, ::num_episodes], per_block["qpos"]]), 0, 1),
            "instruction_id": instruction_id,
            "hand": start.info["hand"],
            "target_robot": start.obs["target"],
            "target_world": start.info["target_world"],
            # [E, K] control steps each chunk's answer took (the latency simulator's draws, or
            # the executor's constant delay as one column).
            "delay_steps": exec_state.delays,
        }

    def rollout(self, key: Key[Array, ""], num_episodes: int, num_steps: int,
                delay_steps: Int[Array, "e k"] | None = None) -> dict[str, Array]:
        """`num_episodes` seeded episodes of `num_steps` control steps, one compiled program
        (compiled once per (num_episodes, num_steps)), with the pipeline's one lower body
        (`rollout_each` for several). Returns device arrays:

        - states [E, T, 36]: g1_36 proprioception System-1 saw at each step; next_states
          [E, T, 36] the proprioception after the step;
        - actions [E, T, 36]: physical g1_36 action sent (rad, then the 8 commands);
          actions_normalised [E, T, 36]: the executor's row before un-normalising;
        - success, fallen, nonfinite [E, T] (bool; success and fallen latched by the task),
          distance [E, T]: the task's distance to its goal after each step (m; reach:
          fingertip to target, push: box to spot in the table plane);
        - instruction_id, hand [E] (int32); target_robot, target_world [E, 3] (the goal at
          reset: the reach target or the push spot); target_world_steps [E, T, 3] the goal
          after each step (the same every step unless the task moves it, as reach_moving does);
        - episode0_qpos [T + 1, nq]: episode 0's joint positions from its reset on (for video);
        - episode0_frames [T, h, w, 3] (uint8), only for a System-2 that reads images: the head
          camera frame System-2 last encoded for episode 0 at each step (the one of the latest
          chunk request);
        - delay_steps [E, K] (int32): the inference delay of each chunk in control steps (with
          a `latency` simulator, K = ceil(T / replan_every); else one column, the executor's).

        `delay_steps` [E, K] (control steps, int) replaces the executor's delay and the latency
        simulator with the given table (`rollout_each`).
        """
        if self.num_lower_bodies != 1:
            raise PipelineError(f"this pipeline runs {self.num_lower_bodies} lower bodies; "
                                "rollout_each returns one record per lower body")
        return self.rollout_each(key, num_episodes, num_steps, delay_steps)[0]

    def check_delay_steps(self, delay_steps: Any, num_episodes: int) -> np.ndarray:
        """A host delay table [num_episodes, K] of whole control steps that the executor can
        play, as int32; a ValueError says what does not fit."""
        if self.latency is not None:
            raise PipelineError("this pipeline simulates its latency; a delay table would "
                                "replace it: build the pipeline without `latency`")
        table = np.asarray(delay_steps)
        if table.ndim != 2 or table.shape[0] != num_episodes or table.shape[1] < 1:
            raise ValueError(f"delay_steps has shape {table.shape}, expected [num_episodes="
                             f"{num_episodes}, chunks >= 1]")
        if not np.issubdtype(table.dtype, np.integer):
            raise ValueError(f"delay_steps must hold whole control steps, got {table.dtype}")
        # Host-side, on concrete values: a delay the schedule cannot play is refused, not
        # silently played out of range inside the program.
        self.executor.validate(self.system1.chunk_len, int(table.max()))
        if table.min() < 0:
            raise ValueError(f"delay_steps must be >= 0, got {int(table.min())}")
        return table.astype(np.int32)

    def rollout_each(self, key: Key[Array, ""], num_episodes: int, num_steps: int,
                     delay_steps: Int[Array, "e k"] | None = None) -> list[dict[str, Array]]:
        """`rollout`'s records once per lower body, in `lower_bodies` order, from one compiled
        program: the same `num_episodes` seeded episodes under each controller. A
        `delay_steps` table (`check_delay_steps`) is an input of the program, not part of it:
        tables of one shape share a compile."""
        if num_episodes < 1 or num_steps < 1:
            raise ValueError(f"num_episodes ({num_episodes}) and num_steps ({num_steps}) must "
                             "be >= 1")
        if delay_steps is not None:
            delay_steps = jnp.asarray(self.check_delay_steps(delay_steps, num_episodes))
        if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            key = jax.random.key_data(key)  # the task carries raw uint32 keys in its info
        records = self._jitted_rollout(self.system1.params, self.system2.params,
                                       jnp.asarray(self.system2.token_ids), key, delay_steps,
                                       num_episodes=int(num_episodes), num_steps=int(num_steps))
        per_block = {name: records.pop(name) for name in PER_BLOCK_RECORDS if name in records}
        if self.num_lower_bodies == 1:  # nothing to slice (and nothing added to a timed call)
            return [{**records, **{name: value[0] for name, value in per_block.items()}}]
        blocks = []
        for block in range(self.num_lower_bodies):
            rows = slice(block * num_episodes, (block + 1) * num_episodes)
            blocks.append({**{name: value[rows] for name, value in records.items()},
                           **{name: value[block] for name, value in per_block.items()}})
        return blocks

    def programs_compiled(self) -> int | None:
        """How many rollout programs this pipeline has compiled so far (one per episode count,
        step count and delay-table shape; None where JAX does not say)."""
        size = getattr(self._jitted_rollout, "_cache_size", None)
        return None if size is None else int(size())

    def instructions_of(self, instruction_ids: Any) -> list[str]:
        return [self.task.instruction(i) for i in np.asarray(instruction_ids)]

