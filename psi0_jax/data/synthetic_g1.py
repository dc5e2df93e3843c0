"""Synthetic g1_36 demonstrations written as a LeRobot dataset: a stand-in for humanoid data.

Post-training and fine-tuning read joint-space LeRobot datasets. Until the scripted MJX expert's
demonstrations (`psi0_jax.envs.tasks.reach_expert`) are wired into the data sources, this generator gives
every joint-space stage something to train and test on without a robot or a download.

Each episode is one of a few tasks with its own motion (a wave, a reach, a grasp, walking, a
turn), on top of per-episode low-frequency sinusoids, so that the instruction tells the model
which motion to produce. Per frame t:
- `actions[t]` is the commanded target, a smooth trajectory in g1_36 order (hand and arm joint
  targets in rad, torso roll/pitch/yaw, base height, vx, vy, yaw rate, target yaw);
- `states[t]` is what a PD-tracked body would measure: a first-order lag of the commands plus a
  little sensor noise. States and actions are therefore related but different quantities, with
  different statistics, as on the real robot.
Everything is a deterministic function of `seed`.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable

import numpy as np
from jaxtyping import Float

from psi0_jax.data.episodes import JointEpisode
from psi0_jax.data.layouts import G1_36
from psi0_jax.data.lerobot import write_lerobot_dataset

FPS = 30.0
TRACKING_RATE = 0.25  # fraction of the command error a PD-tracked joint closes per frame
SENSOR_NOISE = 0.005  # std of the measurement noise on states (rad, m, m/s)
NOMINAL_HEIGHT = 0.75  # m, standing base height

Trajectory = Float[np.ndarray, "T 36"]


def _ramp(u: np.ndarray, start: float, stop: float) -> np.ndarray:
    """0 before `start`, 1 after `stop`, a smoothstep between (u is episode progress in [0, 1])."""
    x = np.clip((u - start) / (stop - start), 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _wave(u, t, commands):
    arm = G1_36.slice("right_arm")
    commands[:, arm.start + 0] -= 1.2 * _ramp(u, 0.0, 0.3)  # shoulder pitch: raise the arm
    commands[:, arm.start + 3] += 0.8 * _ramp(u, 0.0, 0.3)  # elbow
    commands[:, arm.start + 4] += 0.5 * np.sin(2 * np.pi * 1.2 * t) * _ramp(u, 0.3, 0.4)


def _reach(u, t, commands):
    arm = G1_36.slice("left_arm")
    reach = _ramp(u, 0.1, 0.7)
    commands[:, arm.start + 0] -= 0.9 * reach
    commands[:, arm.start + 3] -= 0.6 * reach
    commands[:, G1_36.slice("torso_rpy").start + 1] += 0.2 * reach  # lean forward


def _grasp(u, t, commands):
    commands[:, G1_36.slice("right_arm").start + 0] -= 0.6 * _ramp(u, 0.0, 0.4)
    commands[:, G1_36.slice("right_hand")] += 1.0 * _ramp(u, 0.4, 0.7)[:, None]  # close


def _walk(u, t, commands):
    commands[:, G1_36.slice("base_velocity").start + 0] += 0.4 * _ramp(u, 0.1, 0.4)
    arms = G1_36.span("left_arm", "right_arm")
    swing = 0.2 * np.sin(2 * np.pi * 1.0 * t) * _ramp(u, 0.1, 0.4)
    commands[:, arms.start] += swing  # left shoulder pitch swings against the right
    commands[:, arms.start + 7] -= swing


def _turn(u, t, commands):
    rate = 0.6 * _ramp(u, 0.1, 0.3) * (1.0 - _ramp(u, 0.7, 0.9))
    commands[:, G1_36.slice("base_velocity").start + 2] += rate
    commands[:, G1_36.slice("target_yaw")] += np.cumsum(rate)[:, None] / FPS


@dataclasses.dataclass(frozen=True)
class _Task:
    instruction: str
    motion: Callable[[np.ndarray, np.ndarray, np.ndarray], None]  # adds to commands in place


TASKS = (
    _Task("wave with the right hand", _wave),
    _Task("reach forward with the left arm", _reach),
    _Task("grasp the bottle with the right hand", _grasp),
    _Task("walk forward", _walk),
    _Task("turn left in place", _turn),
)


def _commands(task: _Task, rng: np.random.Generator, num_frames: int) -> Trajectory:
    t = np.arange(num_frames) / FPS
    u = np.linspace(0.0, 1.0, num_frames)
    commands = np.zeros((num_frames, G1_36.dim))
    commands[:, G1_36.slice("base_height")] = NOMINAL_HEIGHT + rng.uniform(-0.03, 0.03)
    # Slow per-episode drift on the upper body, so no two episodes of a task are the same.
    upper = G1_36.span("left_hand", "torso_rpy")
    width = upper.stop - upper.start
    freqs = rng.uniform(0.1, 0.5, width)
    phases = rng.uniform(0, 2 * np.pi, width)
    amplitude = rng.uniform(0.02, 0.08, width)
    commands[:, upper] += amplitude * np.sin(2 * np.pi * freqs * t[:, None] + phases)
    task.motion(u, t, commands)
    return commands


def _track(commands: Trajectory, rng: np.random.Generator) -> Trajectory:
    """States of a body following `commands` with a first-order lag, measured with noise."""
    states = np.empty_like(commands)
    current = commands[0].copy()
    for frame, command in enumerate(commands):
        states[frame] = current
        current = current + TRACKING_RATE * (command - current)
    return states + rng.normal(0.0, SENSOR_NOISE, states.shape)


def synthetic_g1_episodes(num_episodes: int, episode_len: int, seed: int = 0) -> list[JointEpisode]:
    """`num_episodes` g1_36 JointEpisodes of `episode_len` frames; episode k does task k % 5."""
    if num_episodes <= 0 or episode_len <= 0:
        raise ValueError(
            f"need num_episodes > 0 and episode_len > 0, got {num_episodes} and {episode_len}"
        )
    episodes = []
    for index in range(num_episodes):
        rng = np.random.default_rng([seed, index])
        task = TASKS[index % len(TASKS)]
        commands = _commands(task, rng, episode_len)
        episodes.append(JointEpisode(
            path=f"synthetic_g1#episode_index={index}", states=_track(commands, rng),
            actions=commands, instruction=task.instruction, layout=G1_36.name, fps=FPS,
        ))
    return episodes


def write_synthetic_g1_dataset(
    root: str | os.PathLike, num_episodes: int, episode_len: int, seed: int = 0,
    version: str = "v2.1",
) -> str:
    """Write the synthetic episodes as a LeRobot dataset at `root` (atomically); returns root."""
    return write_lerobot_dataset(root, synthetic_g1_episodes(num_episodes, episode_len, seed),
                                 version=version)
