"""Loco-manipulation tasks on the G1 with Dex3-1 hands, in MJX, with language variants.

- `tasks.reach`: `ReachTask` (touch a target with the left or right hand while standing),
  its success predicate `reach_predicate`, the instruction texts, and the pluggable lower-body
  controllers (`make_stance_policy`, `make_system0_policy`).
- `envs.expert`: the scripted whole-body expert and the vectorised demo recorder.
"""

from psi0_jax.envs.tasks.reach import (
    INSTRUCTION_TEMPLATES,
    INSTRUCTIONS,
    LowerBodyPolicy,
    ReachTask,
    build_reach_model,
    instruction_hand,
    make_stance_policy,
    make_system0_policy,
    reach_predicate,
)

__all__ = [
    "INSTRUCTIONS",
    "INSTRUCTION_TEMPLATES",
    "LowerBodyPolicy",
    "ReachTask",
    "build_reach_model",
    "instruction_hand",
    "make_stance_policy",
    "make_system0_policy",
    "reach_predicate",
]
