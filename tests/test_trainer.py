"""The trainer through its public interface: exact resume with the default preset, the learning-rate
schedule, validation with one best checkpoint per metric, and the phases as methods (issue 11.6, 11.7)."""

import json

import pytest
import torch

from nccflow.models.checkpoint import load_checkpoint
from nccflow.training.config import ConfigError, OptimConfig, load_config
from nccflow.training.trainer import Trainer, amp_dtype, lr_factor, train


def _records(folder):
    return [json.loads(line) for line in (folder / "metrics.jsonl").read_text().splitlines()]


def test_resume_is_exact_with_the_default_preset(tmp_path):
    """The synthetic preset as it ships (level dropout 0.1, 2 loader workers, self-supervision from half of
    training, validation at the end, on 4 pairs here), interrupted after 3 of 6 steps and resumed: the same
    loss at every step and the same weights as the uninterrupted run."""
    def config(name):
        return load_config("synthetic", overrides=["optim.steps=6", "log_every=1", "tensorboard=false",
                                                   "data.val_max_samples=4", f"out_dir={tmp_path / name}"])

    assert config("x").model.options.get("level_dropout", 0.1) == 0.1 and config("x").data.workers == 2
    full = train(config("full"), progress=False)
    first = train(config("split"), progress=False, max_steps=3)  # a sitting of 3 steps, as a campaign runs one
    assert first.step == 3
    resumed = train(config("split"), resume=True, progress=False)
    assert resumed.step == 6
    a = [r["total"] for r in _records(tmp_path / "full") if "total" in r]
    b = [r["total"] for r in _records(tmp_path / "split") if "total" in r]
    assert len(a) == len(b) == 6 and a == pytest.approx(b, rel=1e-6)
    wa = load_checkpoint(full.last_checkpoint)["state_dict"]
    wb = load_checkpoint(resumed.last_checkpoint)["state_dict"]
    assert all(torch.allclose(wa[k], wb[k], atol=1e-7) for k in wa)
    va = [r["val"] for r in _records(tmp_path / "full") if "val" in r]
    vb = [r["val"] for r in _records(tmp_path / "split") if "val" in r]
    assert va == vb and len(va) == 1


def test_learning_rate_schedule():
    paper = OptimConfig(lr=1e-4, schedule="exponential", decay_after=300_000, decay_every=200_000, min_lr=1e-8)
    assert lr_factor(paper, 0) == 1.0 and lr_factor(paper, 300_000) == 1.0
    assert lr_factor(paper, 500_000) == pytest.approx(0.5) and lr_factor(paper, 900_000) == pytest.approx(0.125)
    assert lr_factor(paper, 10**8) == pytest.approx(1e-4)  # the floor 1e-8 / 1e-4
    warm = OptimConfig(lr=1e-4, warmup_steps=10)
    assert lr_factor(warm, 0) == pytest.approx(0.1) and lr_factor(warm, 9) == 1.0 and lr_factor(warm, 50) == 1.0
    assert amp_dtype(torch.device("cpu"), True) == torch.bfloat16 and amp_dtype(torch.device("cpu"), False) is None


TINY = ["data.synthetic.size=[64,64]", "data.train=synthetic:8:0", "data.workers=0", "tensorboard=false",
        "log_every=1"]


def test_trainer_phases_and_one_best_checkpoint_per_metric(tmp_path):
    cfg = load_config("synthetic", overrides=[*TINY, "optim.steps=2", f"out_dir={tmp_path}",
                                              "data.val=synthetic:3:9+synthetic:2:7", "data.val_max_samples=null",
                                              "val_metrics=[synthetic#1/epe, synthetic#2/px1]"])
    trainer = Trainer(cfg, progress=False)
    try:
        batch = next(iter(trainer.loader(1)))
        terms = trainer.train_step(batch)
        assert trainer.step == 1 and {"census", "total"} <= set(terms)
        record = trainer.validate()
        assert set(record["val"]) == {"synthetic#1", "synthetic#2"} and record["step"] == 1
        assert (tmp_path / "checkpoints" / "best.pt").is_file()
        assert (tmp_path / "checkpoints" / "best-synthetic#2-px1.pt").is_file()
        path = trainer.save()
        assert path.name == "step_00000001.pt" and load_checkpoint(path)["best"]["synthetic#1/epe"]["value"] > 0
    finally:
        trainer.close()


def test_validation_metric_that_names_no_set_is_a_config_error(tmp_path):
    cfg = load_config("synthetic", overrides=[*TINY, f"out_dir={tmp_path}", "data.val=synthetic:2:9",
                                              "val_metrics=[sintel-clean/epe]"])
    with pytest.raises(ConfigError, match="val_metrics: 'sintel-clean/epe' names no validation set"):
        Trainer(cfg, progress=False)
