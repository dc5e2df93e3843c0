"""Typed, frozen config for a System-0 hyperparameter sweep, and its registry.

A sweep is a grid over PPO's traced hyperparameters (`psi0_jax.system0.ppo.PPOHParams`) times a few
seeds, every member of it trained by one vmapped, jitted program (`psi0_jax.system0.sweep`). An axis
is a tuple of values; an empty tuple keeps the base run's value. Fields that change the
program's shapes (worlds, unroll length, network widths, the learning-rate schedule) cannot
vary inside one program: sweep those with separate runs.
"""

from __future__ import annotations

import dataclasses
import itertools
import math

from psi0_jax.configs.base import Registry, check
from psi0_jax.configs.rl import RLConfig, get_rl_config

# The sweepable axes, in the order the grid is enumerated (the first varies slowest). A test
# pins them to PPOHParams' fields, so the two cannot drift apart.
SWEEP_AXES = ("learning_rate", "clip_eps", "entropy_coef", "value_coef", "gamma", "gae_lambda",
              "reward_scaling", "desired_kl")


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """A grid of PPO hyperparameters x seeds, trained as one program."""

    name: str = "point_mass"  # registry name; the default run directory is runs/rl_sweep/<name>
    rl: RLConfig = dataclasses.field(default_factory=lambda: get_rl_config("point_mass"))
    seeds: int = 2  # members per grid point, seeded rl.seed, rl.seed + 1, ...
    learning_rate: tuple[float, ...] = ()  # Adam step size (the schedule's starting value)
    clip_eps: tuple[float, ...] = ()  # PPO ratio clip
    entropy_coef: tuple[float, ...] = ()  # weight of the entropy bonus
    value_coef: tuple[float, ...] = ()  # weight of the value loss
    gamma: tuple[float, ...] = ()  # discount per env step
    gae_lambda: tuple[float, ...] = ()  # GAE lambda
    reward_scaling: tuple[float, ...] = ()  # reward multiplier before GAE
    desired_kl: tuple[float, ...] = ()  # KL per minibatch the adaptive_kl step size steers to
    devices: int = 1  # local devices the members are split over, dividing them evenly (0 = most)
    score_fraction: float = 0.1  # a member's score: mean episode return over this last share
    run_dir: str = ""  # sweep.json, curves.npz, sweep.png, best/; "" = runs/rl_sweep/<name>
    overwrite: bool = False  # allow replacing an existing run directory
    save_best: bool = True  # write the best member as an RL run directory (best/)

    @property
    def resolved_run_dir(self) -> str:
        return self.run_dir or f"runs/rl_sweep/{self.name}"

    @property
    def swept_axes(self) -> tuple[str, ...]:
        return tuple(axis for axis in SWEEP_AXES if getattr(self, axis))

    def grid(self) -> list[dict[str, float]]:
        """Every grid point as {axis: value} over the swept axes ([{}] when none is swept)."""
        axes = self.swept_axes
        return [dict(zip(axes, values, strict=True))
                for values in itertools.product(*(getattr(self, axis) for axis in axes))]

    @property
    def num_members(self) -> int:
        return len(self.grid()) * self.seeds

    def validate(self) -> None:
        self.rl.validate()
        check(self.seeds >= 1, "seeds", f"must be >= 1, got {self.seeds}")
        check(self.rl.ppo.num_devices == 1, "rl.ppo.num_devices",
              "a sweep splits its members over devices (field `devices`), not one member's "
              f"worlds; leave rl.ppo.num_devices at 1 (got {self.rl.ppo.num_devices})")
        check(self.devices >= 0, "devices", f"must be >= 0 (0 = all), got {self.devices}")
        check(0.0 < self.score_fraction <= 1.0 and math.isfinite(self.score_fraction),
              "score_fraction", f"must be in (0, 1], got {self.score_fraction}")
        for axis in SWEEP_AXES:
            values = getattr(self, axis)
            check(len(set(values)) == len(values), axis, f"repeats a value: {values}")
            for value in values:
                # Each member must be a valid PPO config: reuse its range checks, naming the axis.
                try:
                    dataclasses.replace(self.rl.ppo, **{axis: value}).validate()
                except ValueError as error:
                    raise type(error)(f"sweep axis {axis!r}, value {value!r}: {error}") from None


SWEEP_CONFIGS: Registry[SweepConfig] = Registry("rl sweep")


@SWEEP_CONFIGS.register("point_mass")
def _point_mass() -> SweepConfig:
    """Three step sizes x 4 seeds of the toy reach task: 12 runs in one program, about a minute
    on a 2-core CPU."""
    return SweepConfig(name="point_mass", rl=get_rl_config("point_mass"), seeds=4,
                       learning_rate=(1e-3, 3e-3, 1e-2))


@SWEEP_CONFIGS.register("debug")
def _debug() -> SweepConfig:
    """Two step sizes x 2 seeds of the G1 at the `debug` scale (8 worlds, 8 updates each): a
    check that the MJX G1 sweeps on a CPU, not a study. Its 50-step episodes end in the second
    half of the run only, so that half is scored."""
    return SweepConfig(name="debug", rl=get_rl_config("debug"), seeds=2,
                       learning_rate=(3e-4, 1e-3), score_fraction=0.5)


def get_sweep_config(name: str) -> SweepConfig:
    config = SWEEP_CONFIGS.get(name)
    config.validate()
    return config
