"""AdamW with linear warmup, a cosine or constant schedule and global-norm clipping."""

from __future__ import annotations

import optax

from psi0_jax.configs.system1 import OptimizerConfig


def make_schedule(config: OptimizerConfig, num_steps: int) -> optax.Schedule:
    if config.schedule == "constant":
        after_warmup = optax.constant_schedule(config.learning_rate)
    else:
        after_warmup = optax.cosine_decay_schedule(
            init_value=config.learning_rate,
            decay_steps=max(num_steps - config.warmup_steps, 1),
            alpha=config.final_lr_fraction,
        )
    if config.warmup_steps == 0:
        return after_warmup
    warmup = optax.linear_schedule(0.0, config.learning_rate, config.warmup_steps)
    return optax.join_schedules([warmup, after_warmup], [config.warmup_steps])


def make_optimizer(config: OptimizerConfig, num_steps: int) -> optax.GradientTransformation:
    adamw = optax.adamw(
        learning_rate=make_schedule(config, num_steps),
        b1=config.b1,
        b2=config.b2,
        eps=config.eps,
        weight_decay=config.weight_decay,
    )
    if config.grad_clip_norm > 0:
        return optax.chain(optax.clip_by_global_norm(config.grad_clip_norm), adamw)
    return adamw
