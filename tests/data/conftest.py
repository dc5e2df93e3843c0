"""A small synthetic EgoDex dataset shared by the data tests (written once per module)."""

from __future__ import annotations

import pytest

from psi0_jax.data.synthetic_egodex import write_synthetic_dataset

NUM_EPISODES = 6
EPISODE_LEN = 40


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("egodex")
    paths = write_synthetic_dataset(root, NUM_EPISODES, EPISODE_LEN, seed=0)
    return str(root), paths
