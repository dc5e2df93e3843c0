"""The System-2 benchmark on the tiny preset: the prompt it times has the asked-for length, and
its rows carry the fields scripts read."""

import json

import pytest

from psi0_jax.bench import system2


def test_prompt_holds_the_frames_image_tokens_and_the_asked_for_text():
    source, ids = system2.build_source("tiny", (240, 320), 64, feature_dim=64, dtype="float32")
    # 240 x 320 -> 256 x 320 under the reference rules (multiples of 32): 8 x 10 merged tokens.
    assert source.resized_hw == (256, 320) and source.num_image_tokens == 80
    assert ids.shape == (1, 80 + 64) and source.num_tokens == 80 + 64
    assert int((ids == source.model_config.image_token_id).sum()) == 80
    with pytest.raises(ValueError, match="--text-tokens 4: the chat template alone"):
        system2.build_source("tiny", (240, 320), 4, feature_dim=64, dtype="float32")


def test_prefill_row_is_written_with_its_latency(tmp_path):
    (row,) = system2.main(["--parts", "prefill", "--repeats", "2", "--out", str(tmp_path),
                           "--name", "s2"])
    assert row["bench"] == "prefill_b1" and row["latency_s"] > 0 and row["images_per_s"] > 0
    assert row["tokens"] == row["image_tokens"] + 64
    written = json.loads(next(tmp_path.glob("s2_*.json")).read_text())
    assert written["rows"][0]["latency_s"] == row["latency_s"]
