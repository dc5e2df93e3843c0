"""The sharded train step on 8 simulated CPU devices matches one device."""

import json
import os
import subprocess
import sys

import numpy as np

from tests.xla_flags import suite_xla_flags


def test_eight_device_mesh_matches_one_device():
    # The suite's fast-compile flags (tests/xla_flags.py), with simulated devices.
    env = {**os.environ, "JAX_PLATFORMS": "cpu",
           "XLA_FLAGS": suite_xla_flags("--xla_force_host_platform_device_count=8")}
    worker = os.path.join(os.path.dirname(__file__), "mesh_worker.py")
    out = subprocess.run([sys.executable, worker], env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    single = np.array(result["single"]["losses"])
    assert np.all(np.isfinite(single)) and single[-1] < single[0]
    for name in ("data8", "data4_fsdp2"):
        np.testing.assert_allclose(result[name]["losses"], single, rtol=2e-5, err_msg=name)
    assert result["single"]["sharded_params"] == 0
    assert result["data8"]["sharded_params"] == 0  # data parallel replicates weights
    assert result["data4_fsdp2"]["sharded_params"] > 0  # FSDP splits the large ones
