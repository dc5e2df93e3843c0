"""`make demo`: System-1 task-space pretraining end to end on generated EgoDex-format data.

1. writes a small synthetic EgoDex-format dataset (HDF5, ARKit joint names, task text);
2. pretrains the MM-DiT action expert with flow matching (CPU, a few minutes);
3. reloads the checkpoint from its directory alone and samples action chunks for held-out
   windows, reporting wrist and fingertip errors against a hold-still baseline.
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys

import jax
import numpy as np

from psi0_jax.cli import config_from_cli
from psi0_jax.configs.registry import TRAIN_CONFIGS
from psi0_jax.eval.system1 import LoadedExpert, load_action_expert
from psi0_jax.layouts import EGODEX48, FINGERTIPS, HANDS
from psi0_jax.train.trainer import build_dataset, train


def chunk_errors(loaded: LoadedExpert, batch: dict[str, np.ndarray], key: jax.Array,
                 num_samples: int = 8) -> dict:
    """Mean Euclidean errors (cm) of one sampled chunk, of the mean of `num_samples` chunks (an
    estimate of the conditional mean, which minimises squared error), and of holding still."""
    observation = {k: batch[k] for k in ("context_tokens", "context_mask", "proprio")}
    samples = [loaded.act(observation, k) for k in jax.random.split(key, num_samples)]
    target = loaded.to_physical(batch["actions"])
    hold = np.broadcast_to(loaded.to_physical(batch["proprio"][:, None, :]), target.shape)

    def point_error(chunk, fields):
        errors = [np.linalg.norm(chunk[..., EGODEX48.slice(f)] - target[..., EGODEX48.slice(f)],
                                 axis=-1) for f in fields]
        return 100.0 * float(np.mean(errors))

    wrists = [f"{h}_wrist_pos" for h in HANDS]
    tips = [f"{h}_{t}_tip" for h in HANDS for t in FINGERTIPS]
    mean_sample = np.mean(samples, axis=0)
    return {
        "wrist_error_cm": point_error(samples[0], wrists),
        "fingertip_error_cm": point_error(samples[0], tips),
        f"mean_of_{num_samples}_wrist_error_cm": point_error(mean_sample, wrists),
        f"mean_of_{num_samples}_fingertip_error_cm": point_error(mean_sample, tips),
        "hold_still_wrist_error_cm": point_error(hold, wrists),
        "hold_still_fingertip_error_cm": point_error(hold, tips),
    }


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    config = config_from_cli(TRAIN_CONFIGS, "demo", argv, prog="python -m psi0_jax.demo")
    if "--resume" not in argv:  # the demo is re-runnable: it replaces its own run directory
        config = dataclasses.replace(config, overwrite=True)
    print(f"[demo] stage 1/2: task-space pretraining ({config.name}) on generated EgoDex data")
    result = train(config)

    print("[demo] stage 2/2: reload the checkpoint from disk and sample action chunks")
    loaded = load_action_expert(result.run_dir, expected_layout="egodex48")
    # Held-out episodes: the same generator with another seed, normalised with the checkpoint's
    # statistics (as a deployed model would be).
    heldout_config = dataclasses.replace(
        loaded.config, seed=loaded.config.seed + 1,
        data=dataclasses.replace(loaded.config.data, path=os.path.join(result.run_dir, "heldout"),
                                 num_synthetic_episodes=8),
    )
    dataset = build_dataset(heldout_config, result.run_dir, loaded.state_stats,
                            loaded.action_stats)
    batch = next(dataset.batches(64, seed=12345))
    errors = chunk_errors(loaded, batch, jax.random.key(7))
    eval_path = os.path.join(result.run_dir, "eval.json")
    with open(eval_path, "w") as f:
        json.dump({"step": loaded.step, "num_heldout_chunks": 64, **errors}, f, indent=2)

    print(f"[demo] final training loss {result.final_loss:.4f} at step {result.final_step}")
    print(f"[demo] held-out chunks ({loaded.config.flow.num_sample_steps} Euler steps): wrist error "
          f"{errors['wrist_error_cm']:.2f} cm, fingertips {errors['fingertip_error_cm']:.2f} cm; "
          f"mean of 8 samples {errors['mean_of_8_wrist_error_cm']:.2f} / "
          f"{errors['mean_of_8_fingertip_error_cm']:.2f} cm; holding still "
          f"{errors['hold_still_wrist_error_cm']:.2f} / {errors['hold_still_fingertip_error_cm']:.2f} cm")
    print(f"[demo] checkpoint: {result.checkpoint_dir}")
    print(f"[demo] metrics:    {result.metrics_path}  (TensorBoard: {result.run_dir}/tensorboard)")
    print(f"[demo] loss plot:  {result.plot_path}")
    print(f"[demo] eval:       {eval_path}")


if __name__ == "__main__":
    main()
