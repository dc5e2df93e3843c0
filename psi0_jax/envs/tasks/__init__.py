"""Loco-manipulation tasks on the G1 with Dex3-1 hands, in MJX, with language variants.

- `tasks.common`: `G1ManipulationTask` (the g1_36 interface, the 30 Hz step with System-0 at
  50 Hz, proprioception, the fall test), the `LocoManipulationTask` protocol the closed loop
  drives, and the pluggable lower-body controllers (`make_stance_policy`, `make_system0_policy`).
- `tasks.reach`: `ReachTask` (touch a target with the left or right hand while standing),
  its success predicate `reach_predicate` and the instruction texts.
- `tasks.reach_moving`: `MovingReachTask`, the reach task with its target on a smooth seeded
  path (a circle or an oscillation), where acting on stale observations misses.
- `tasks.push`: `PushTask` (walk to a table and push a box onto a marked spot), its success
  predicate `push_predicate` and instruction texts.
- `envs.expert`, `envs.push_expert`: the scripted experts and the vectorised demo recorder.

`make_task(config)` builds the task a config (a task config or a demo config) names.
"""

from __future__ import annotations

from psi0_jax.configs.tasks import MovingReachTaskConfig, PushTaskConfig, ReachTaskConfig
from psi0_jax.envs.tasks.common import (
    G1ManipulationTask,
    LocoManipulationTask,
    LowerBodyController,
    LowerBodyInputs,
    LowerBodyPolicy,
    make_stance_policy,
    make_system0_policy,
)
from psi0_jax.envs.tasks.push import (
    PUSH_INSTRUCTION_TEMPLATES,
    PUSH_INSTRUCTIONS,
    PushTask,
    build_push_model,
    push_predicate,
)
from psi0_jax.envs.tasks.reach import (
    INSTRUCTION_TEMPLATES,
    INSTRUCTIONS,
    ReachTask,
    build_reach_model,
    instruction_hand,
    reach_predicate,
)
from psi0_jax.envs.tasks.reach_moving import MovingReachTask, target_on_path

# Most specific config type first: a MovingReachTaskConfig is also a ReachTaskConfig.
_TASKS: tuple[tuple[type, type[G1ManipulationTask]], ...] = (
    (MovingReachTaskConfig, MovingReachTask),
    (ReachTaskConfig, ReachTask),
    (PushTaskConfig, PushTask),
)


def make_task(config, lower_body_policy: LowerBodyPolicy | None = None) -> G1ManipulationTask:
    """The task a `ReachTaskConfig` / `PushTaskConfig` (or a demo config holding one in
    `.task`) describes, around `lower_body_policy` (None: the scripted stance)."""
    task_config = getattr(config, "task", config)
    for config_type, task_type in _TASKS:
        if isinstance(task_config, config_type):
            return task_type(task_config, lower_body_policy=lower_body_policy)
    raise TypeError(f"no task takes a {type(task_config).__name__}; known configs: "
                    f"{[t.__name__ for t, _ in _TASKS]}")


__all__ = [
    "INSTRUCTIONS",
    "INSTRUCTION_TEMPLATES",
    "PUSH_INSTRUCTIONS",
    "PUSH_INSTRUCTION_TEMPLATES",
    "G1ManipulationTask",
    "LocoManipulationTask",
    "LowerBodyController",
    "LowerBodyInputs",
    "LowerBodyPolicy",
    "MovingReachTask",
    "PushTask",
    "ReachTask",
    "build_push_model",
    "build_reach_model",
    "instruction_hand",
    "make_stance_policy",
    "make_system0_policy",
    "make_task",
    "push_predicate",
    "reach_predicate",
    "target_on_path",
]
