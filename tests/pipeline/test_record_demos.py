"""`make demos` (the demo's stage 3): expert episodes recorded in MJX become a LeRobot dataset
that reads back exactly, with a record of what was recorded; bad requests fail before the
(minutes-long) rollout and never touch an existing dataset."""

import dataclasses
import json
import os

import numpy as np
import pytest

from psi0_jax.configs.camera import VISUAL_RANDOMIZATIONS, CameraConfig, VisualRandomizationConfig
from psi0_jax.configs.tasks import ReachExpertConfig, get_task_config
from psi0_jax.data.lerobot import read_lerobot_dataset
from psi0_jax.pipeline import record_demos

# Eight worlds per rollout, the debug recording's own batch: the program the reach-task tests
# run for their shared demonstrations (tests/conftest.py). 10 episodes take two rollouts of it,
# the second cut to 2 episodes.
BATCH_EPISODES = get_task_config("debug").recording.num_episodes
NUM_EPISODES = BATCH_EPISODES + 2


def _config(num_episodes: int = NUM_EPISODES):
    entry = get_task_config("debug")
    return dataclasses.replace(entry, recording=dataclasses.replace(
        entry.recording, num_episodes=num_episodes))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, reach_task):
    """The debug recording through `record_dataset`, its rollouts run on the session's debug
    task with its default expert: the same computation as the task and expert the recorder
    builds, whose jitted rollout `reach_demos` has already traced and compiled (a fresh task
    would trace the MJX rollout again, which takes longer than running it)."""
    config = _config()
    assert config.task == reach_task.config and config.expert == ReachExpertConfig()
    record = record_demos.record_demonstrations

    def on_the_session_task(task, num_episodes, episode_steps, key, expert=None, **kwargs):
        assert task.config == reach_task.config and expert is not None
        # No expert: the session task's default one, the expert of `reach_demos`.
        return record(reach_task, num_episodes, episode_steps, key, **kwargs)

    out = str(tmp_path_factory.mktemp("demos") / "reach")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(record_demos, "record_demonstrations", on_the_session_task)
        return record_demos.record_dataset(config, out, seed=3, batch_episodes=BATCH_EPISODES)


def test_dataset_reads_back_the_kept_episodes(recorded):
    assert recorded.num_recorded == NUM_EPISODES
    assert 1 <= recorded.num_kept <= NUM_EPISODES
    assert recorded.success_rate == pytest.approx(recorded.num_kept / NUM_EPISODES)
    episodes = read_lerobot_dataset(recorded.root, expected_layout="g1_36")
    assert len(episodes) == recorded.num_kept
    assert sum(len(e.actions) for e in episodes) == recorded.frames
    for episode in episodes:
        assert episode.states.shape == episode.actions.shape == (len(episode.actions), 36)
        assert np.all(np.isfinite(episode.states)) and np.all(np.isfinite(episode.actions))
        assert ("left" in episode.instruction) != ("right" in episode.instruction)
        assert episode.fps == 30.0
    # Each rollout drew its own worlds: no two kept episodes start from the same state.
    starts = {tuple(np.round(e.states[0], 5)) for e in episodes}
    assert len(starts) == len(episodes)


def test_recording_record_says_what_was_recorded(recorded):
    record = json.load(open(os.path.join(recorded.root, record_demos.RECORD_FILE)))
    assert record["task"] == "debug" and record["seed"] == 3 and record["version"] == "v3.0"
    assert record["num_kept"] == recorded.num_kept and record["frames"] == recorded.frames


def test_an_existing_dataset_is_kept_without_overwrite(recorded):
    before = sorted(os.listdir(recorded.root))
    with pytest.raises(FileExistsError, match="--overwrite"):
        record_demos.record_dataset(_config(), recorded.root)
    assert sorted(os.listdir(recorded.root)) == before


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"version": "v1.6"}, "--version"),
    ({"batch_episodes": 0}, "batch_episodes"),
])
def test_bad_arguments_are_refused_before_the_rollout(tmp_path, kwargs, message):
    with pytest.raises(ValueError, match=message):
        record_demos.record_dataset(_config(), str(tmp_path / "out"), **kwargs)
    assert not (tmp_path / "out").exists()


def test_cli_refuses_an_occupied_folder_with_one_line(tmp_path):
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "file").write_text("keep me")
    with pytest.raises(SystemExit, match="not empty"):
        record_demos.main(["--task", "debug", "--out", str(tmp_path / "taken")])
    assert (tmp_path / "taken" / "file").read_text() == "keep me"


def test_scene_state_is_recorded_per_frame(recorded):
    """observation.environment_state holds the target in the robot frame, named per dim."""
    from psi0_jax.data.lerobot import environment_state_names

    assert environment_state_names(recorded.root) == ["target_x", "target_y", "target_z"]
    for episode in read_lerobot_dataset(recorded.root):
        scene = episode.environment_state
        assert scene.shape == (episode.num_frames, 3) and np.isfinite(scene).all()
        # In front of the robot, on the side of the hand the instruction names.
        assert (scene[:, 0] > 0.05).all()
        side = 1.0 if "left" in episode.instruction else -1.0
        assert (side * scene[0, 1] > 0).all()


def test_camera_flags_need_each_other_and_an_even_size():
    recording = get_task_config("debug").recording
    with pytest.raises(ValueError, match="recording.camera_depth"):
        dataclasses.replace(recording, camera_depth=True).validate()
    view = dataclasses.replace(recording.camera_view, width=33, height=24)
    with pytest.raises(ValueError, match="recording.camera_view"):
        dataclasses.replace(recording, camera=True, camera_view=view).validate()
    with pytest.raises(SystemExit):
        record_demos.main(["--task", "debug", "--camera-size", "64x48"])  # needs --camera
    with pytest.raises(SystemExit):
        record_demos.main(["--task", "debug", "--depth"])  # needs --camera too
    randomized = dataclasses.replace(recording.camera_view,
                                     randomization=VISUAL_RANDOMIZATIONS.get("mild"))
    with pytest.raises(ValueError, match="recording.camera_view.randomization"):
        dataclasses.replace(recording, camera_view=randomized).validate()
    with pytest.raises(ValueError, match=r"camera_view.randomization.pixel_noise.*\[0, 0.2\]"):
        bad = dataclasses.replace(recording.camera_view, randomization=VisualRandomizationConfig(
            pixel_noise=0.5))
        dataclasses.replace(recording, camera=True, camera_view=bad).validate()
    with pytest.raises(SystemExit):
        record_demos.main(["--task", "debug", "--visual-randomization", "mild"])  # --camera
    with pytest.raises(SystemExit):  # argparse: not a preset
        record_demos.main(["--task", "debug", "--camera", "--visual-randomization", "wild"])


def test_visual_randomization_flag_reaches_the_camera_config(monkeypatch, tmp_path):
    """`--visual-randomization NAME` sets the preset on the camera view, after --camera-size."""
    seen = {}

    def record_dataset(config, out, *args):
        seen["view"] = config.recording.camera_view
        raise RuntimeError("stop before the rollout")

    monkeypatch.setattr(record_demos, "record_dataset", record_dataset)
    with pytest.raises(SystemExit, match="stop before the rollout"):
        record_demos.main(["--task", "debug", "--out", str(tmp_path / "out"), "--camera",
                           "--camera-size", "64x48", "--visual-randomization", "strong"])
    assert (seen["view"].width, seen["view"].height) == (64, 48)
    assert seen["view"].randomization == VISUAL_RANDOMIZATIONS.get("strong")


@pytest.mark.slow
def test_camera_records_the_head_view_as_a_video_column(tmp_path):
    # Two short episodes at 32x24, kept whatever their outcome: one small program to compile.
    # 30 steps (1 s) is long enough for the reaching hand to enter the view.
    entry = get_task_config("debug")
    recording = dataclasses.replace(
        entry.recording, num_episodes=2, episode_steps=30, only_successful=False,
        camera=True, camera_depth=True,
        camera_view=dataclasses.replace(entry.recording.camera_view, width=32, height=24,
                                        rows_per_block=8))
    config = dataclasses.replace(entry, recording=recording)
    result = record_demos.record_dataset(config, str(tmp_path / "cam"), seed=1)
    assert result.num_kept == 2
    episodes = read_lerobot_dataset(result.root, expected_layout="g1_36", images=True,
                                    depth=True)
    for episode in episodes:
        assert episode.images.shape == (len(episode.actions), 24, 32, 3)
        # The floor is in view, a metre or two ahead of and below the head camera.
        assert episode.depth.shape == (len(episode.actions), 24, 32)
        assert 0.3 < float(np.median(episode.depth)) < 5.0
        # Every frame shows the floor, the reset's one included (the camera posed at reset).
        assert (episode.images.mean(axis=(1, 2, 3)) > 10).all()
        # The arm moves in view: frames change over the episode.
        change = np.abs(episode.images[-1].astype(np.int32) - episode.images[0]).mean()
        assert change > 0.5, change
    record = json.load(open(os.path.join(result.root, record_demos.RECORD_FILE)))
    assert {k: v for k, v in record["camera"].items() if k != "visual_randomization"} == {
        "width": 32, "height": 24, "depth": True}
    assert record["camera"]["visual_randomization"]["preset"] == "off"
    assert not record["camera"]["visual_randomization"]["enabled"]
    info = json.load(open(os.path.join(result.root, "meta", "info.json")))
    assert info["features"]["observation.images.head"]["shape"] == [24, 32, 3]
    assert info["features"]["observation.images.head_depth"]["shape"] == [24, 32, 1]


def _mode_colour(frame: np.ndarray) -> tuple[int, ...]:
    colours, counts = np.unique(frame.reshape(-1, 3), axis=0, return_counts=True)
    return tuple(colours[np.argmax(counts)])


@pytest.mark.slow
def test_visual_randomization_varies_frames_by_episode_not_physics(reach_task, reach_demos,
                                                                   reach_demo_key):
    """The shared debug recording's episodes (same key, sizes), now with a randomised camera:
    the physics is the same; each episode keeps one draw for all its frames (the floor, the
    commonest colour of a flat, directionally lit plane, is one colour per episode) while the
    episodes differ; and the same key records the same frames again."""
    from psi0_jax.envs.tasks.reach_expert import record_demonstrations

    recording = get_task_config("debug").recording
    view = CameraConfig(width=32, height=24, rows_per_block=8,
                        randomization=VisualRandomizationConfig(
                            color_scale=(0.7, 1.3), brightness=(0.7, 1.3), light_angle=0.5,
                            ambient_scale=(0.7, 1.3), camera_pos=0.02, camera_rot=0.03))
    key = reach_demo_key
    demos = record_demonstrations(reach_task, recording.num_episodes, recording.episode_steps,
                                  key, camera=view)
    for name in ("hand", "instruction_id", "target_world"):
        np.testing.assert_array_equal(demos[name], reach_demos[name])
    np.testing.assert_allclose(demos["states"], reach_demos["states"], atol=1e-4)
    images = demos["images"]
    assert images.shape == (recording.num_episodes, recording.episode_steps, 24, 32, 3)
    floors = []
    for episode in images:
        modes = {_mode_colour(frame) for frame in episode}
        assert len(modes) == 1, modes
        floors.append(modes.pop())
    assert len(set(floors)) == len(floors), floors
    again = record_demonstrations(reach_task, recording.num_episodes, recording.episode_steps,
                                  key, camera=view)
    np.testing.assert_array_equal(again["images"], images)
