"""Run in a subprocess with 8 simulated CPU devices: the same train steps on three meshes.

Prints one JSON line: the losses per mesh and how many parameters FSDP actually sharded.
"""

import json
import os

os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=8")

import jax  # noqa: E402

from psi0_jax.bench.system1 import synthetic_batch  # noqa: E402
from psi0_jax.configs.registry import get_train_config  # noqa: E402
from psi0_jax.configs.system1 import MeshConfig  # noqa: E402
from psi0_jax.runs import sharding  # noqa: E402
from psi0_jax.runs.optimizer import make_optimizer  # noqa: E402
from psi0_jax.system1.action_expert import ActionExpert  # noqa: E402
from psi0_jax.system1.state import create_train_state  # noqa: E402
from psi0_jax.system1.step import jit_train_step, make_train_step  # noqa: E402


def losses_on(mesh_config: MeshConfig, devices, num_steps: int = 3):
    config = get_train_config("debug")
    expert = ActionExpert(config.model, config.flow)
    optimizer = make_optimizer(config.optim, config.num_steps)
    mesh = sharding.make_mesh(mesh_config, devices)
    chunk, tokens = config.data.chunk_len, config.data.num_context_tokens

    def init(key):
        return create_train_state(expert.init(key, chunk, tokens), optimizer)

    abstract = jax.eval_shape(init, jax.random.key(0))
    state = jax.jit(init, out_shardings=sharding.tree_shardings(mesh, abstract))(jax.random.key(0))
    step = jit_train_step(make_train_step(expert, optimizer, 0.9), mesh, abstract)
    batch = jax.device_put(synthetic_batch(jax.random.key(1), config.model, 8, chunk, tokens),
                           sharding.batch_sharding(mesh))
    losses = []
    for _ in range(num_steps):
        state, metrics = step(state, batch, jax.random.key(2))
        losses.append(float(metrics["loss"]))
    sharded = sum(1 for leaf in jax.tree.leaves(state.params)
                  if len(leaf.sharding.device_set) > 1 and not leaf.sharding.is_fully_replicated)
    return losses, sharded


def main():
    devices = jax.devices()
    assert len(devices) == 8, devices
    result = {}
    for name, mesh_config, devs in [
        ("single", MeshConfig(data=1), devices[:1]),
        ("data8", MeshConfig(data=8), devices),
        ("data4_fsdp2", MeshConfig(data=4, fsdp=2), devices),
    ]:
        losses, sharded = losses_on(mesh_config, devs)
        result[name] = {"losses": losses, "sharded_params": sharded}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
