"""Training under torchrun: two CPU processes, gloo, DistributedDataParallel."""

import json
import os
import subprocess
import sys

import pytest
import torch

from models import checkpoint


@pytest.mark.slow
def test_two_process_torchrun_on_cpu(tmp_path, traj_dir):
    out = tmp_path / "ddp"
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "models", "train-dynamics", "--preset", "tiny", "--data", str(traj_dir),
        "--out", str(out), "--steps", "3", "--device", "cpu", "--num-threads", "1",
        "--no-progress", "--test-fraction", "0.25",
        "--decoder-warmup-steps", "1",  # steps 2 and 3 train every part
    ]  # fmt: skip
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    meta = checkpoint.read_meta(out)
    assert meta["extra"]["step"] == 3 and meta["extra"]["finished"]
    assert "losses/test" in meta["extra"]["metrics"]
    # both ranks saved their RNG state; rank 0 saved the shared (synchronised) weights
    assert (out / "train_state_rank0.pt").exists() and (out / "train_state_rank1.pt").exists()
    shared = torch.load(out / "train_state.pt", weights_only=False)
    assert shared["step"] == 3
    ranks = [torch.load(out / f"train_state_rank{r}.pt", weights_only=False) for r in (0, 1)]
    assert ranks[0]["rng"]["numpy"] != ranks[1]["rng"]["numpy"]  # different batches per rank
    assert ranks[0]["param_checksum"] == ranks[1]["param_checksum"]  # gradients were averaged
    printed = json.loads(proc.stdout[proc.stdout.index("{") :])
    assert printed["step"] == 3
