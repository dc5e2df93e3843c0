"""Two `jax.distributed` processes on one machine (loopback, 2 CPU devices each) train the
`debug` config through the real entry point exactly like one process with 4 devices."""

import os
import socket
import subprocess
import sys

import jax
import numpy as np
import pytest

from psi0_jax.runs import checkpoints, distributed
from psi0_jax.runs.metrics import read_metrics
from psi0_jax.system1.inference import load_action_expert

TIMEOUT_S = 300
COMPARED = ("loss", "grad_norm", "param_norm", "learning_rate")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in distributed.ENV_VARS}
    return {**env, "JAX_PLATFORMS": "cpu",
            "XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}", **extra}


def _pretrain(tmp_path, name: str) -> list[str]:
    return [sys.executable, "-m", "psi0_jax.system1.pretrain", "--config", "debug",
            "--num-steps", "4", "--optim.warmup-steps", "2", "--log-every", "1",
            # fsdp over all 4 devices: the batch and the large parameters are split across both
            # processes, so the step and the checkpoint each need both of them.
            "--mesh.fsdp", "4", "--no-tensorboard",
            "--run-dir", str(tmp_path / name), "--data.path", str(tmp_path / "data")]


def _finish(procs: list[subprocess.Popen]) -> list[tuple[int, str]]:
    results = []
    try:
        for proc in procs:
            out, _ = proc.communicate(timeout=TIMEOUT_S)
            results.append((proc.returncode, out))
    finally:
        for proc in procs:  # a process left waiting on a dead peer must not outlive the test
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return results


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("distributed")
    # The single-process reference also writes the synthetic data both runs read.
    (code, out), = _finish([subprocess.Popen(
        _pretrain(tmp_path, "single"), env=_env(4), stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT, text=True)])
    assert code == 0, out[-3000:]
    address = f"127.0.0.1:{_free_port()}"
    procs = [
        subprocess.Popen(
            _pretrain(tmp_path, "multi"), stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, env=_env(2, PSI0_COORDINATOR_ADDRESS=address, PSI0_NUM_PROCESSES="2",
                                PSI0_PROCESS_ID=str(rank)))
        for rank in range(2)
    ]
    results = _finish(procs)
    for rank, (code, out) in enumerate(results):
        assert code == 0, f"process {rank}:\n{out[-3000:]}"
    return tmp_path, results


@pytest.mark.slow  # three training processes (make test-all)
def test_two_processes_match_one_process_with_as_many_devices(runs):
    tmp_path, results = runs
    assert "mesh {'data': 1, 'fsdp': 4} over 2 process(es)" in results[0][1]
    assert "[psi0_jax]" not in results[1][1]  # the other process prints nothing of its own
    single = read_metrics(str(tmp_path / "single" / "metrics.jsonl"))
    multi = read_metrics(str(tmp_path / "multi" / "metrics.jsonl"))
    assert [r["step"] for r in multi] == [1, 2, 3, 4]  # one writer: no duplicated records
    for key in COMPARED:
        np.testing.assert_allclose([r[key] for r in multi], [r[key] for r in single],
                                   rtol=1e-5, err_msg=key)
    for name in ("config.json", "summary.json", "loss.png"):
        assert (tmp_path / "multi" / name).exists(), name


@pytest.mark.slow  # three training processes (make test-all)
def test_the_multi_process_checkpoint_restores(runs):
    tmp_path, _ = runs
    multi_dir = str(tmp_path / "multi" / "checkpoints")
    ckpt = checkpoints.Checkpointer(multi_dir, read_only=True)
    try:
        assert ckpt.all_steps() == [4]
        assert ckpt.restore_assets()["step"] == 4
    finally:
        ckpt.close()
    multi = load_action_expert(str(tmp_path / "multi"))
    single = load_action_expert(str(tmp_path / "single"))
    assert multi.step == 4
    for a, b in zip(jax.tree.leaves(multi.params), jax.tree.leaves(single.params), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("env, message", [
    ({"PSI0_NUM_PROCESSES": "2"}, "PSI0_COORDINATOR_ADDRESS, PSI0_PROCESS_ID missing"),
    ({"PSI0_COORDINATOR_ADDRESS": "localhost", "PSI0_NUM_PROCESSES": "2",
      "PSI0_PROCESS_ID": "0"}, "PSI0_COORDINATOR_ADDRESS='localhost' is not host:port"),
    ({"PSI0_COORDINATOR_ADDRESS": "localhost:1234", "PSI0_NUM_PROCESSES": "two",
      "PSI0_PROCESS_ID": "0"}, "PSI0_NUM_PROCESSES='two' is not an integer"),
    ({"PSI0_COORDINATOR_ADDRESS": "localhost:1234", "PSI0_NUM_PROCESSES": "2",
      "PSI0_PROCESS_ID": "2"}, "PSI0_PROCESS_ID=2 must be in 0 .."),
])
def test_malformed_environment_names_the_variable(env, message):
    with pytest.raises(distributed.DistributedConfigError, match=message.replace("(", r"\(")):
        distributed.initialize_from_env(env)


def test_no_environment_means_one_process():
    assert distributed.initialize_from_env({}) is False
