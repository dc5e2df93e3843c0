import dataclasses

import pytest

from psi0_jax.configs.base import ConfigError, from_dict, to_dict
from psi0_jax.configs.envs import (
    ENV_CONFIGS,
    CommandConfig,
    G1LocomotionConfig,
    RandomizationConfig,
    get_env_config,
)


def test_registry_has_default_and_debug():
    for name in ("g1_locomotion", "debug"):
        get_env_config(name).validate()
    with pytest.raises(KeyError, match="did you mean|Did you mean"):
        ENV_CONFIGS.get("debgu")


def test_ranges_stay_within_playground_and_amo_defaults():
    commands = CommandConfig()
    # Velocities as Playground's G1 (DESIGN.md section 2), the rest within AMO's.
    assert -1.0 <= commands.vx[0] and commands.vx[1] <= 1.0
    assert -0.5 <= commands.vy[0] and commands.vy[1] <= 0.5
    assert 0.45 <= commands.base_height[0] and commands.base_height[1] <= 0.80


@pytest.mark.parametrize("change, field", [
    (dict(commands=CommandConfig(vx=(0.5, -0.5))), "env.commands.vx"),
    (dict(commands=CommandConfig(standing_probability=1.5)), "env.commands.standing_probability"),
    (dict(randomization=RandomizationConfig(action_delay_steps=2)),
     "env.randomization.action_delay_steps"),
    (dict(obs_history=0), "env.obs_history"),
    (dict(fall_height=0.9), "env.fall_height"),
])
def test_validate_names_the_field(change, field):
    config = dataclasses.replace(G1LocomotionConfig(), **change)
    with pytest.raises(ConfigError, match=field):
        config.validate()


def test_json_round_trip():
    config = get_env_config("debug")
    assert from_dict(G1LocomotionConfig, to_dict(config)) == config


def test_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        G1LocomotionConfig().obs_history = 5  # type: ignore[misc]
