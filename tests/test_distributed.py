"""DistributedDataParallel under torchrun (gloo, 2 CPU processes) against one process on the same batch."""

import os
import socket
import subprocess
import sys

import torch

from nccflow.checkpoint import load_checkpoint
from nccflow.config import load_config
from nccflow.train import step_batch, train

# The synthetic preset at 64x64 with every flow head live (not zero-initialised), photometric augmentation and
# self-supervision from the first step: every layer gets a gradient at every step. Level dropout is off because
# each rank draws its own (as in UFlow), which one process on the joint batch cannot reproduce.
SETTINGS = ["data.synthetic.size=[64,64]", "data.train=synthetic:16:0", "data.val=", "data.workers=0",
            "model.options.zero_heads=false", "model.options.level_dropout=0.0", "augment.photometric=true",
            "selfsup_start_fraction=0.0", "optim.steps=3", "log_every=1", "checkpoint_every=0", "tensorboard=false"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_rank_batches_are_slices_of_the_joint_batch():
    joint = step_batch(100, 4, seed=3, step=7, rank=0, world=1)
    assert step_batch(100, 2, 3, 7, rank=0, world=2) + step_batch(100, 2, 3, 7, rank=1, world=2) == joint
    assert step_batch(100, 2, 3, 7, 0, 2) != step_batch(100, 2, 3, 7, 1, 2)


def test_ddp_two_processes_equal_one_process_on_the_joint_batch(tmp_path):
    """3 steps of 2 ranks x batch 1 == 3 steps of 1 process x batch 2: every parameter of every layer."""
    ddp = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    args = [a for s in SETTINGS for a in ("--set", s)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "nccflow", "train", "--batch-size", "1", "--out", str(ddp),
           "--no-progress", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "effective batch 2" in proc.stderr
    ckpts = list((ddp / "checkpoints").glob("step_*.pt"))
    assert [c.name for c in ckpts] == ["step_00000003.pt"]  # only rank 0 writes
    saved = load_checkpoint(ckpts[0])
    assert set(saved["rng"]) == {"0", "1"} and not torch.equal(saved["rng"]["0"]["torch"], saved["rng"]["1"]["torch"])

    config = load_config("synthetic", overrides=[*SETTINGS, "optim.batch_size=2", f"out_dir={tmp_path / 'one'}"])
    reference = load_checkpoint(train(config, progress=False).last_checkpoint)["state_dict"]
    weights = saved["state_dict"]
    assert weights.keys() == reference.keys()
    # One process on batch 2 and two on batch 1 round differently (other convolution batch sizes), and Adam
    # turns the gradients' last bits into visible changes where a gradient is near its epsilon: the typical
    # element agrees to 1e-6, none differs by half a step. A layer whose gradient were rank 0's alone would
    # move by about a step (lr) in most of its elements, the two samples being different.
    lr = config.optim.lr
    for name, value in weights.items():
        diff = (value - reference[name]).abs()
        assert diff.median() < 1e-6 and diff.max() < 0.5 * lr, (name, diff.median().item(), diff.max().item())
