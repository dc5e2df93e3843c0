import dataclasses
import json

import pytest

from psi0_jax.configs.base import ConfigError, from_dict, to_json
from psi0_jax.configs.registry import TRAIN_CONFIGS, get_train_config
from psi0_jax.configs.system1 import TrainConfig
from psi0_jax.runs.cli import config_from_cli


def test_every_registered_config_validates():
    for name in TRAIN_CONFIGS.names():
        config = get_train_config(name)
        config.validate()
        assert config.name == name


def test_unknown_name_suggests_the_closest():
    with pytest.raises(KeyError, match="Did you mean 'debug'"):
        get_train_config("debgu")
    with pytest.raises(KeyError, match="pretrain_egodex"):
        get_train_config("pretrain_egodx")


def test_config_round_trips_through_json():
    config = get_train_config("debug")
    assert from_dict(TrainConfig, json.loads(to_json(config))) == config


@pytest.mark.parametrize(
    ("replace", "field"),
    [
        (lambda c: dataclasses.replace(c, data=dataclasses.replace(c.data, batch_size=-4)),
         "data.batch_size"),
        (lambda c: dataclasses.replace(c, data=dataclasses.replace(c.data, chunk_len=400)),
         "data.chunk_len"),
        (lambda c: dataclasses.replace(c, flow=dataclasses.replace(c.flow, time_sampler="gauss")),
         "flow.time_sampler"),
        (lambda c: dataclasses.replace(c, model=dataclasses.replace(c.model, num_heads=5)),
         "model.num_heads"),
        (lambda c: dataclasses.replace(c, num_steps=0), "num_steps"),
        (lambda c: dataclasses.replace(c, flow=dataclasses.replace(c.flow, rtc_max_delay=-1)),
         "flow.rtc_max_delay"),
        # The debug chunk is 8 actions: a delay of 8 would leave none to learn.
        (lambda c: dataclasses.replace(c, flow=dataclasses.replace(
            c.flow, training_rtc=True, rtc_max_delay=c.data.chunk_len)), "flow.rtc_max_delay"),
    ],
)
def test_out_of_range_fields_are_named(replace, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        replace(get_train_config("debug")).validate()


def test_cli_overrides_any_field():
    config = config_from_cli(
        TRAIN_CONFIGS, "debug",
        ["--config", "debug", "--num-steps", "7", "--optim.learning-rate", "0.01",
         "--flow.time-sampler", "beta", "--flow.training-rtc", "--flow.rtc-max-delay", "3"],
    )
    assert config.num_steps == 7
    assert config.optim.learning_rate == 0.01
    assert config.flow.time_sampler == "beta"
    assert config.flow.training_rtc and config.flow.rtc_max_delay == 3
    assert config.model == get_train_config("debug").model


def test_cli_unknown_config_exits_with_hint():
    with pytest.raises(SystemExit, match="did you mean|Did you mean"):
        config_from_cli(TRAIN_CONFIGS, "debug", ["--config", "dmeo"])


def test_joint_space_stages_follow_psi0s_recipe():
    post, fine = get_train_config("posttrain_g1"), get_train_config("finetune_g1")
    assert (post.data.chunk_len, post.optim.learning_rate, post.optim.schedule) == (16, 1e-4,
                                                                                     "constant")
    assert (fine.data.chunk_len, fine.optim.learning_rate, fine.optim.schedule) == (30, 1e-4,
                                                                                     "cosine")
    assert (fine.data.batch_size, fine.num_steps, fine.model.dtype) == (128, 40_000, "bfloat16")
    for config in (post, fine):
        assert config.data.action_layout == "g1_36" and config.data.source == "lerobot"
    assert post.init_from == "runs/pretrain_egodex" and fine.init_from == "runs/posttrain_g1"
    # Training-time real-time chunking with max delay 8 in fine-tuning, as the debug chain's.
    assert not post.flow.training_rtc
    for config in (fine, get_train_config("finetune_debug")):
        assert config.flow.training_rtc and config.flow.rtc_max_delay == 8
    # The delay must stay below the chunk, but only matters with the flag on.
    dataclasses.replace(get_train_config("debug"), flow=dataclasses.replace(
        fine.flow, training_rtc=False)).validate()
    with pytest.raises(ConfigError, match=r"flow\.rtc_max_delay.*below data\.chunk_len=8"):
        dataclasses.replace(get_train_config("debug"), flow=fine.flow).validate()
    # The debug chain keeps the debug model, so each stage can start from the one before.
    debug = get_train_config("debug")
    for name, parent in (("posttrain_debug", "debug"), ("finetune_debug", "posttrain_debug")):
        config = get_train_config(name)
        assert config.model == debug.model and config.init_from == f"runs/{parent}"


def test_cli_init_from_empty_trains_from_scratch():
    config = config_from_cli(TRAIN_CONFIGS, "posttrain_g1", ["--init-from", ""])
    assert config.init_from == "" and config.name == "posttrain_g1"
    config = config_from_cli(TRAIN_CONFIGS, "posttrain_g1", ["--init-from", "runs/other"])
    assert config.init_from == "runs/other"
