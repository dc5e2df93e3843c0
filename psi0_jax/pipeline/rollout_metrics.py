"""The metrics of closed-loop rollouts (`Pipeline.rollout` records), shared by the evaluation
(`pipeline.evaluate`) and the delay sweep (`pipeline.delay_sweep`): success with a Wilson
interval, time to success, falls, diverged physics, distances, action jerk and command
tracking. Pure functions of host (or device) arrays.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from psi0_jax.data.layouts import G1_LOCOMOTION_COMMANDS, G1_UPPER_BODY
from psi0_jax.envs.g1 import constants as c
from psi0_jax.envs.g1.interface import wrap_angle
from psi0_jax.system0.evaluate import COMMAND_DIMS

WILSON_Z = 1.959963984540054  # two-sided 95% normal quantile
_ANGLE_COMMANDS = ("torso_roll", "torso_pitch", "torso_yaw", "target_yaw")


def wilson_interval(successes: int, trials: int, z: float = WILSON_Z) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) with no trials.

    Unlike the normal approximation it stays inside [0, 1] and is not empty at 0 or n
    successes, which is where small evaluations often land.
    """
    if trials <= 0:
        return 0.0, 1.0
    p = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    return max(0.0, centre - half), min(1.0, centre + half)


def action_jerk(actions: np.ndarray, dt: float) -> float | None:
    """Mean |third difference| of the upper-body targets over time / dt^3 (rad/s^3);
    `actions` [E, T, 36]. None with fewer than 4 steps."""
    upper = np.asarray(actions, np.float64)[:, :, G1_UPPER_BODY]
    if upper.shape[1] < 4:
        return None
    return float(np.mean(np.abs(np.diff(upper, n=3, axis=1))) / dt ** 3)


def command_tracking_error(actions: np.ndarray, next_states: np.ndarray, fallen: np.ndarray
                           ) -> dict[str, float | None]:
    """Per command dim, mean |command - measured after the step| over upright steps."""
    commanded = np.asarray(actions, np.float64)[..., G1_LOCOMOTION_COMMANDS]
    measured = np.asarray(next_states, np.float64)[..., G1_LOCOMOTION_COMMANDS]
    error = commanded - measured
    upright = ~np.asarray(fallen, bool)
    out: dict[str, float | None] = {}
    for i, name in enumerate(COMMAND_DIMS):
        e = np.asarray(wrap_angle(error[..., i])) if name in _ANGLE_COMMANDS else error[..., i]
        out[name] = float(np.mean(np.abs(e[upright]))) if upright.any() else None
    return out


def summarize_rollout(records: dict[str, Any], control_dt: float) -> dict[str, Any]:
    """The metrics of one `Pipeline.rollout` (host arrays or device arrays)."""
    r = {k: np.asarray(v) for k, v in records.items()}
    num_episodes, num_steps = r["success"].shape
    diverged = r["nonfinite"].any(axis=1)
    # The task latches success until a fall; a diverged world was reset mid-episode, so its
    # latched flags describe a different episode: it counts as a failure.
    succeeded = r["success"][:, -1] & ~diverged
    fell = r["fallen"].any(axis=1)
    first = np.argmax(r["success"], axis=1)
    times = (first[succeeded] + 1) * control_dt
    successes = int(succeeded.sum())
    lo, hi = wilson_interval(successes, num_episodes)
    by_hand = {}
    for index, side in enumerate(c.SIDES):
        mask = r["hand"] == index
        by_hand[side] = float(succeeded[mask].mean()) if mask.any() else None
    return {
        "num_episodes": int(num_episodes),
        "num_steps": int(num_steps),
        "control_dt": float(control_dt),
        "successes": successes,
        "success_rate": successes / num_episodes,
        "success_ci95": [lo, hi],
        "time_to_success_s": float(np.median(times)) if successes else None,
        "time_to_success_mean_s": float(np.mean(times)) if successes else None,
        "fall_rate": float(fell.mean()),
        "nonfinite_reset_rate": float(diverged.mean()),
        "final_distance_m": float(np.mean(r["distance"][:, -1])),
        "min_distance_m": float(np.mean(r["distance"].min(axis=1))),
        "action_jerk": action_jerk(r["actions"], control_dt),
        "command_tracking_error": command_tracking_error(r["actions"], r["next_states"],
                                                         r["fallen"]),
        "success_rate_by_hand": by_hand,
        "success_per_episode": [bool(x) for x in succeeded],
    }
