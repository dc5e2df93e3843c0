"""The pure System-1 train step: flow-matching loss, AdamW, EMA, and a non-finite guard."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh

from psi0_jax.runs import sharding
from psi0_jax.system1.action_expert import ActionExpert
from psi0_jax.system1.state import TrainState

Batch = dict[str, jax.Array]
TrainStep = Callable[[TrainState, Batch, jax.Array], tuple[TrainState, dict[str, jax.Array]]]


def ema_decay_at(step: jax.Array, ema_decay: float, warmup: bool) -> jax.Array:
    """The EMA decay of optimizer step `step` (0-based): `ema_decay`, or with `warmup` the
    ramp min(ema_decay, (1 + t) / (10 + t)), which lets the average follow the weights while
    they move fast early on and settles at `ema_decay` after about 10 / (1 - ema_decay) steps."""
    if not warmup:
        return jnp.asarray(ema_decay, jnp.float32)
    t = step.astype(jnp.float32)
    return jnp.minimum(ema_decay, (1.0 + t) / (10.0 + t))


def make_train_step(
    expert: ActionExpert, optimizer: optax.GradientTransformation, ema_decay: float,
    ema_warmup: bool = True,
) -> TrainStep:
    """`train_step(state, batch, key)`; the step's noise is `fold_in(key, state.step)`, so a
    resumed run draws exactly what an uninterrupted one would."""

    # The named scopes label the step's parts in profiles (`psi0_jax.bench.profile` sums
    # kernel time by scope); they change nothing in the computation.
    def scoped_loss(params, batch: Batch, key: jax.Array):
        with jax.named_scope("flow_loss"):
            return expert.loss(params, batch, key)

    def train_step(state: TrainState, batch: Batch, key: jax.Array):
        step_key = jax.random.fold_in(key, state.step)
        (loss, metrics), grads = jax.value_and_grad(scoped_loss, has_aux=True)(
            state.params, batch, step_key
        )
        with jax.named_scope("grad_norm"):
            grad_norm = optax.tree.norm(grads)
        with jax.named_scope("optimizer"):
            updates, opt_state = optimizer.update(grads, state.opt_state, state.params)
            params = optax.apply_updates(state.params, updates)
        if ema_decay > 0:
            with jax.named_scope("ema"):
                decay = ema_decay_at(state.step, ema_decay, ema_warmup)
                ema_params = jax.tree.map(
                    lambda e, p: (decay * e + (1.0 - decay) * p).astype(e.dtype),
                    state.ema_params, params)
        else:
            ema_params = params

        # A non-finite loss or gradient freezes the state at the last good values and records
        # the step; the host stops the run when it next looks.
        healthy = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & (state.nonfinite_step < 0)

        def keep_if_healthy(new, old):
            return jax.tree.map(lambda n, o: jnp.where(healthy, n, o), new, old)

        with jax.named_scope("guard"):
            new_state = TrainState(
                step=jnp.where(healthy, state.step + 1, state.step),
                params=keep_if_healthy(params, state.params),
                ema_params=keep_if_healthy(ema_params, state.ema_params),
                opt_state=keep_if_healthy(opt_state, state.opt_state),
                nonfinite_step=jnp.where(
                    (state.nonfinite_step < 0) & ~healthy, state.step, state.nonfinite_step
                ),
            )
        with jax.named_scope("metrics"):
            param_norm = optax.tree.norm(state.params)
        metrics = {**metrics, "loss": loss, "grad_norm": grad_norm, "param_norm": param_norm}
        return new_state, metrics

    return train_step


def jit_train_step(train_step: TrainStep, mesh: Mesh, abstract_state: TrainState) -> TrainStep:
    """Jit with explicit shardings and the state donated (its buffers are reused in place)."""
    state_shardings = sharding.tree_shardings(mesh, abstract_state)
    return jax.jit(
        train_step,
        in_shardings=(state_shardings, sharding.batch_sharding(mesh), sharding.replicated(mesh)),
        out_shardings=(state_shardings, sharding.replicated(mesh)),
        donate_argnums=0,
    )
