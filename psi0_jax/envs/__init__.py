"""Simulated G1 (with Dex3-1 hands) in MJX, its tasks, and System-0's interface to them.

- `envs.g1.constants`: joint, body, site, geom and sensor names; `joint_indices` for addresses.
- `envs.g1.model`: `g1_assets_dir`, `build_g1_model(robot_config)`, `default_qpos`.
- `envs.g1.randomize`: `randomize(model, rng) -> (model_batch, in_axes)` for brax's wrappers.
- `envs.base`: `MjxEnv`, a brax `Env` over an `mjx.Model` in `self.sys`.
- `envs.g1.interface`: System-0's contract (the 8 commands, the actor frame, heading kinematics).
- `envs.gait`: the gait clock and the command-dependent reference pose.
- `envs.wrappers`: `wrap_for_training`, per-world models, curriculum progress.
"""
