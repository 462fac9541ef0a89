"""DistributedDataParallel under torchrun (gloo, 2 CPU processes) against one process on the same batch."""

import json
import os
import socket
import subprocess
import sys

import pytest
import torch

from nccflow.data import from_spec
from nccflow.evaluation.evaluate import evaluate
from nccflow.inference.estimator import Estimator
from nccflow.models.checkpoint import load_checkpoint, model_from_checkpoint
from nccflow.training.config import load_config
from nccflow.training.trainer import step_batch, train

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


def _validation(folder):
    lines = (folder / "metrics.jsonl").read_text().splitlines()
    return [json.loads(line)["val"] for line in lines if '"val"' in line]


def test_ddp_two_processes_equal_one_process_on_the_joint_batch(tmp_path):
    """3 steps of 2 ranks x batch 1 == 3 steps of 1 process x batch 2: every parameter of every layer; the
    validation, shared between the two ranks (3 pairs: 2 on rank 0, 1 on rank 1), equals one process's."""
    ddp = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    settings = [*SETTINGS, "data.val=synthetic:3:9", "val_every=3"]
    args = [a for s in settings for a in ("--set", s)]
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

    config = load_config("synthetic", overrides=[*settings, "optim.batch_size=2", f"out_dir={tmp_path / 'one'}"])
    reference = load_checkpoint(train(config, progress=False).last_checkpoint)["state_dict"]
    weights = saved["state_dict"]
    assert weights.keys() == reference.keys()
    # One process on batch 2 and two on batch 1 round differently (other convolution batch sizes), and Adam
    # turns the gradients' last bits into visible changes where a gradient is near its epsilon: the typical
    # element agrees to a twentieth of a step (below 1e-6 on a 2-core CPU without AVX-512, up to 2.3e-6 with it;
    # lr 2e-4). Adam moves an element by at most about lr per step, so after 3 steps two runs differ nowhere by more
    # than 6 lr (1.2 lr seen with AVX-512, where those last bits differ more). A layer whose gradient were rank 0's
    # alone would move by about a step in most of its elements, the two samples being different: the median says so.
    lr = config.optim.lr
    for name, value in weights.items():
        diff = (value - reference[name]).abs()
        assert diff.median() < 0.05 * lr and diff.max() < 6 * lr, (name, diff.median().item(), diff.max().item())
    # The shared validation of the final weights equals one process evaluating the same weights on all 3 pairs.
    (shared,) = _validation(ddp)
    model = model_from_checkpoint(saved)
    # float32 as the trainer validates ("auto" is bfloat16 on a CPU with AVX-512-BF16)
    alone = evaluate(Estimator(model, device="cpu", precision="float32"), from_spec("synthetic:3:9", size=(64, 64)),
                     progress=False)
    assert shared["synthetic"]["epe"] == pytest.approx(alone["image"]["epe"], rel=1e-6)
    assert shared["synthetic"]["flall"] == pytest.approx(alone["image"]["flall"], rel=1e-6)


SCRIPT = """
import os, sys
import nccflow.losses.objective as objective
from nccflow.training.config import load_config
from nccflow.training.trainer import TrainingError, train

real, calls = objective.smoothness_loss, []

def nan_on_rank_1_at_step_1(*args, **kwargs):
    calls.append(1)
    value = real(*args, **kwargs)
    return value * float("nan") if os.environ["RANK"] == "1" and len(calls) > 2 else value

objective.smoothness_loss = nan_on_rank_1_at_step_1
try:
    train(load_config("synthetic", overrides=sys.argv[1:]), progress=False)
except TrainingError as e:
    print(f"rank {os.environ['RANK']} stopped: {e}", flush=True)
    sys.exit(3)
"""


def test_a_non_finite_loss_on_one_rank_stops_every_rank(tmp_path):
    script = tmp_path / "nan_run.py"
    script.write_text(SCRIPT)
    settings = [s for s in SETTINGS if not s.startswith("optim.steps")] + ["optim.steps=5", f"out_dir={tmp_path / 'r'}"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), str(script), *settings]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          timeout=240)
    assert proc.returncode != 0
    assert "rank 1 stopped: non-finite loss at step 1: smooth" in proc.stdout, proc.stdout + proc.stderr[-2000:]
    assert "rank 0 stopped: non-finite loss at step 1: on another rank" in proc.stdout
    assert not list((tmp_path / "r" / "checkpoints").glob("step_*.pt"))  # nothing written after the bad step


def _torchrun(*args, env=None):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "nccflow", "train", "--batch-size", "1", "--no-progress", *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"},
                          timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]


def test_ddp_resume_restores_every_ranks_rng(tmp_path):
    """With level dropout on (each rank draws its own), 2 + 2 resumed steps under torchrun equal 4 steps: every
    rank's RNG state is saved and restored, not rank 0's for all."""
    settings = [s for s in SETTINGS if "level_dropout" not in s and not s.startswith("optim.steps")]
    settings.append("model.options.level_dropout=0.5")
    args = [a for s in settings for a in ("--set", s)]
    _torchrun("--steps", "4", "--out", str(tmp_path / "full"), *args)
    _torchrun("--steps", "2", "--out", str(tmp_path / "split"), *args)
    _torchrun("--steps", "4", "--out", str(tmp_path / "split"), "--resume", *args)
    full = load_checkpoint(tmp_path / "full" / "checkpoints" / "step_00000004.pt")["state_dict"]
    split = load_checkpoint(tmp_path / "split" / "checkpoints" / "step_00000004.pt")["state_dict"]
    assert all(torch.equal(full[k], split[k]) for k in full)
