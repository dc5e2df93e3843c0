"""Simulated G1 (with Dex3-1 hands) in MJX, and System-0's locomotion task.

- `envs.g1.constants`: joint, body, site, geom and sensor names; `joint_indices` for addresses.
- `envs.g1.model`: `g1_assets_dir`, `build_g1_model(robot_config)`, `default_qpos`.
- `envs.g1.randomize`: `randomize(model, rng) -> (model_batch, in_axes)` for brax's wrappers.
- `envs.base`: `MjxEnv`, a brax `Env` over an `mjx.Model` in `self.sys`.
- `envs.locomotion`: `G1LocomotionEnv` (15 targets out, 8 commands in, 50 Hz).
- `envs.rewards`: the pure reward terms; `envs.wrappers`: `wrap_for_training`.
"""
