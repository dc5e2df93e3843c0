"""Typed, frozen configs for System-0's RL runs: which environment, PPO, and the run around it.

`RLConfig` composes an environment config (the G1 locomotion task of `configs/envs.py`, or the
toy point mass), a `PPOConfig`, evaluation settings and the host loop's settings (run directory,
logging and checkpoint cadence). `python -m psi0_jax.system0.train --config NAME` picks an entry of
`RL_CONFIGS`; every field can be overridden from the command line.

Both the env config and the PPO config carry an episode length (the env's is what its own tests
and brax's wrappers read, PPO's is the time limit the trainer applies); for the G1 they must
agree, and `validate()` says so rather than letting one silently win.
"""

from __future__ import annotations

import dataclasses
import math

from psi0_jax.configs.base import Registry, check, check_choice
from psi0_jax.configs.envs import G1LocomotionConfig, get_env_config
from psi0_jax.configs.ppo import PPO_CONFIGS, PPOConfig

ENV_NAMES = ("g1_locomotion", "point_mass")


@dataclasses.dataclass(frozen=True)
class PointMassConfig:
    """The toy reach task of `psi0_jax.system0.toy_envs.PointMassReach` (its constructor's arguments)."""

    dt: float = 0.05  # seconds per env step
    max_accel: float = 4.0  # acceleration at |action| = 1
    damping: float = 1.0  # linear drag, so velocities stay bounded
    wind_scale: float = 0.5  # hidden wind acceleration is uniform in [-wind_scale, wind_scale]^2
    start_range: float = 1.0  # start and goal are uniform in [-start_range, start_range]^2
    arena: float = 2.0  # leaving [-arena, arena]^2 terminates the episode
    proximity_scale: float = 0.5  # distance at which the proximity reward falls to 1/e
    control_cost: float = 0.01  # weight of |action|^2

    def validate(self, prefix: str = "point_mass") -> None:
        for name in ("dt", "max_accel", "start_range", "arena", "proximity_scale"):
            value = getattr(self, name)
            check(math.isfinite(value) and value > 0, f"{prefix}.{name}",
                  f"must be positive, got {value}")
        for name in ("damping", "wind_scale", "control_cost"):
            value = getattr(self, name)
            check(math.isfinite(value) and value >= 0, f"{prefix}.{name}",
                  f"must be >= 0, got {value}")
        check(self.start_range < self.arena, f"{prefix}.start_range",
              f"{self.start_range} must be smaller than arena = {self.arena}")


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Seeded evaluation of the deterministic policy, and the rollout video."""

    num_episodes: int = 32  # episodes run in parallel (one world each)
    seed: int = 1  # root seed of the evaluation episodes (apart from training's, on purpose)
    episode_length: int = 0  # env steps per episode; 0 = the training time limit
    at_end: bool = True  # evaluate (and render) once training finishes
    render: bool = True  # write rollout.mp4 of one episode into the run directory
    # A run trained with welded fingers (g1.robot.lock_fingers) is judged where it will run:
    # on the full model, whose fingers move under their own PD control. False: on the locked one.
    full_model: bool = True
    video_steps: int = 250  # env steps in the video (at 50 Hz, 5 s for the G1)
    video_width: int = 320  # pixels
    video_height: int = 240  # pixels

    def validate(self, prefix: str = "evaluation") -> None:
        check(self.num_episodes >= 1, f"{prefix}.num_episodes", "must be >= 1")
        check(self.episode_length >= 0, f"{prefix}.episode_length", "must be >= 0")
        check(self.video_steps >= 1, f"{prefix}.video_steps", "must be >= 1")
        # H.264 encoders want even frame sizes (4:2:0 chroma subsampling).
        for name in ("video_width", "video_height"):
            value = getattr(self, name)
            check(value >= 16 and value % 2 == 0, f"{prefix}.{name}",
                  f"must be an even number >= 16, got {value}")


@dataclasses.dataclass(frozen=True)
class RLConfig:
    """One System-0 training run: environment + PPO + host loop + evaluation."""

    name: str = "g1_locomotion"  # registry name this config came from
    env_name: str = "g1_locomotion"  # which environment: "g1_locomotion" or "point_mass"
    g1: G1LocomotionConfig = G1LocomotionConfig()  # used when env_name == "g1_locomotion"
    point_mass: PointMassConfig = PointMassConfig()  # used when env_name == "point_mass"
    ppo: PPOConfig = PPOConfig()  # rollout shape, optimisation, networks (ppo.seed is unused)
    evaluation: EvalConfig = EvalConfig()  # evaluation and video after training
    domain_randomization: bool = True  # G1 only: per-world friction, masses, PD gains (g1.randomization)
    seed: int = 0  # root of every RNG stream of the run (network init, worlds, rollouts)
    run_dir: str = ""  # checkpoints, metrics, plots, eval.json, video; "" = runs/rl/<name>
    overwrite: bool = False  # allow replacing an existing run directory
    resume: bool = False  # continue from the newest checkpoint in run_dir
    # A warm start (brax's restore_params, rsl_rl's load_run): the actor, critic and observation
    # statistics of another run's newest checkpoint (its directory or checkpoints/ folder) start
    # this run; optimiser, step-size schedule, update count, curriculum and worlds start afresh,
    # so a trained policy can go on under another recipe. Ignored by --resume, whose checkpoint
    # already holds them.
    init_from: str = ""
    updates_per_call: int = 10  # PPO updates per jitted call (Python logs between calls)
    time_limit_s: float = 0.0  # wall-clock budget: save and evaluate after the chunk past it; 0 = none
    log_every: int = 10  # updates per metrics record (a multiple of updates_per_call)
    checkpoint_every: int = 50  # updates between checkpoints (the last update is always saved)
    keep_checkpoints: int = 3  # newest checkpoints kept on disk
    # False saves the learner alone (params, optimiser, observation statistics: ~6 MB of arrays
    # for g1_locomotion, where the 8,192 worlds' state is ~650 MB uncompressed).
    checkpoint_worlds: bool = True  # save the worlds' state too; False: resume into new episodes
    tensorboard: bool = True  # also write TensorBoard event files

    @property
    def resolved_run_dir(self) -> str:
        # Under runs/rl/ so that System-0's "debug" never collides with System-1's runs/debug.
        return self.run_dir or f"runs/rl/{self.name}"

    @property
    def env_episode_length(self) -> int:
        """The time limit of training episodes, in env steps."""
        return self.ppo.episode_length

    @property
    def fingers_locked(self) -> bool:
        """Whether the G1 trains with welded finger joints."""
        return self.env_name == "g1_locomotion" and self.g1.robot.lock_fingers

    def validate(self) -> None:
        check_choice(self.env_name, ENV_NAMES, "env_name")
        if self.env_name == "g1_locomotion":
            self.g1.validate("g1")
            check(self.ppo.episode_length == self.g1.episode_length, "ppo.episode_length",
                  f"{self.ppo.episode_length} differs from g1.episode_length = "
                  f"{self.g1.episode_length}; set both to the same value")
        else:
            self.point_mass.validate()
        self.ppo.validate()
        self.evaluation.validate()
        check(self.ppo.seed == 0 or self.ppo.seed == self.seed, "ppo.seed",
              f"the run's seed is the top-level `seed` ({self.seed}); leave ppo.seed at 0")
        check(self.updates_per_call >= 1, "updates_per_call", "must be >= 1")
        for name in ("log_every", "checkpoint_every"):
            value = getattr(self, name)
            # Logging and saving happen between jitted calls, so their cadence must land there.
            check(value >= 1 and value % self.updates_per_call == 0, name,
                  f"must be a positive multiple of updates_per_call = {self.updates_per_call}, "
                  f"got {value}")
        check(self.keep_checkpoints >= 1, "keep_checkpoints", "must be >= 1")
        check(math.isfinite(self.time_limit_s) and self.time_limit_s >= 0, "time_limit_s",
              f"must be >= 0 seconds (0 = no limit), got {self.time_limit_s}")
        check(not (self.overwrite and self.resume), "resume",
              "resume and overwrite exclude each other")


RL_CONFIGS: Registry[RLConfig] = Registry("rl")


@RL_CONFIGS.register("debug")
def _debug() -> RLConfig:
    """The G1 locomotion task shrunk to run on a 2-core CPU in a few minutes (mostly compiling):
    8 worlds, 8-step unrolls, 8 updates (past the 50-step episodes, so returns get logged), a
    short evaluation and a 2 s video of its first episode."""
    env = get_env_config("debug")
    return RLConfig(
        name="debug",
        env_name="g1_locomotion",
        g1=env,
        ppo=PPOConfig(num_envs=8, unroll_length=8, episode_length=env.episode_length,
                      num_updates=8, update_epochs=2, num_minibatches=2,
                      actor_hidden_sizes=(32, 32), critic_hidden_sizes=(32, 32),
                      activation="silu", init_log_std=-1.0),
        evaluation=EvalConfig(num_episodes=4, episode_length=50, video_steps=50),
        updates_per_call=2,
        log_every=2,
        checkpoint_every=4,
    )


@RL_CONFIGS.register("point_mass")
def _point_mass() -> RLConfig:
    """The toy reach task: learns in well under a minute on CPU (a check of the whole loop)."""
    return RLConfig(
        name="point_mass",
        env_name="point_mass",
        ppo=PPO_CONFIGS.get("point_mass"),
        evaluation=EvalConfig(num_episodes=64, video_steps=100),
        updates_per_call=10,
        log_every=10,
        checkpoint_every=20,
    )


@RL_CONFIGS.register("g1_locomotion")
def _g1_locomotion() -> RLConfig:
    """Full scale on one GPU: 8,192 worlds x 20-step unrolls (~164k transitions per update),
    500 updates (~82M env steps), the batch shape public MJX G1 joystick runs use.

    The step size adapts to the policy's KL: a constant 3e-4 keeps its size while the action
    noise shrinks, so the KL per minibatch outgrows PPO's trust region, most samples end up
    clipped and the return plateaus (docs/experiments/g1_locomotion_h100_run2.md)."""
    env = get_env_config("g1_locomotion")
    return RLConfig(
        name="g1_locomotion",
        env_name="g1_locomotion",
        g1=env,
        ppo=PPOConfig(num_envs=8192, unroll_length=20, episode_length=env.episode_length,
                      # Two 9-minute H100 runs reach ~40M env steps each (~250 updates): the
                      # run's length is what they can do, so the curriculum (which ramps over
                      # progress = update / num_updates) reaches full strength within them.
                      num_updates=500, update_epochs=4, num_minibatches=32,
                      learning_rate=3e-4, lr_schedule="adaptive_kl", desired_kl=0.01,
                      # Clipped per network: one shared clip of 1 against a gradient norm of
                      # ~7 (mostly the critic's) left the actor a sliver of its step.
                      max_grad_norm=1.0, actor_max_grad_norm=1.0, critic_max_grad_norm=5.0,
                      gamma=0.97, gae_lambda=0.95,
                      entropy_coef=5e-3, actor_hidden_sizes=(512, 256, 128),
                      critic_hidden_sizes=(512, 256, 128), activation="silu",
                      # A std floor keeps exploring the stepping the gait clock asks for.
                      init_log_std=-0.5, min_std=0.1),
        evaluation=EvalConfig(num_episodes=256, video_steps=500),
        updates_per_call=10,
        log_every=10,
        checkpoint_every=100,
    )


@RL_CONFIGS.register("g1_locomotion_locked")
def _g1_locomotion_locked() -> RLConfig:
    """`g1_locomotion` trained on the model with welded finger joints (`g1.robot.lock_fingers`,
    the same as `--config g1_locomotion --g1.robot.lock-fingers` but with its own run
    directory): 14 fewer joints and actuators to simulate, the same observation layout, and
    evaluated on the full 43-actuator model (`evaluation.full_model`)."""
    base = _g1_locomotion()
    robot = dataclasses.replace(base.g1.robot, lock_fingers=True)
    return dataclasses.replace(base, name="g1_locomotion_locked",
                               g1=dataclasses.replace(base.g1, robot=robot))


def get_rl_config(name: str) -> RLConfig:
    config = RL_CONFIGS.get(name)
    config.validate()
    return config
