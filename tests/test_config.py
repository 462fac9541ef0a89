"""Configuration accepts what people type and refuses the rest with one line naming the key (issue 11.3)."""

import pytest

from nccflow.cli.main import main
from nccflow.training.config import ConfigError, load_config


def test_numbers_from_overrides_yaml_and_typed_flags(tmp_path, monkeypatch):
    assert load_config("synthetic", overrides=["optim.lr=1e-4"]).optim.lr == 1e-4
    (tmp_path / "c.yaml").write_text("optim:\n  lr: 1e-4\n  steps: 1e6\nseed: '7'\n")  # YAML 1.1: '1e-4' is a string
    cfg = load_config("synthetic", tmp_path / "c.yaml")
    assert cfg.optim.lr == 1e-4 and isinstance(cfg.optim.lr, float)
    assert cfg.optim.steps == 1_000_000 and isinstance(cfg.optim.steps, int) and cfg.seed == 7
    seen = {}
    monkeypatch.setattr("nccflow.training.trainer.train", lambda config, **kw: seen.setdefault("config", config) and 1 / 0)
    with pytest.raises(ZeroDivisionError):
        main(["train", "--lr", "1e-05", "--steps", "5", "--seed", "3", "--out", str(tmp_path / "r")])
    config = seen["config"]
    assert config.optim.lr == 1e-5 and config.optim.steps == 5 and config.seed == 3 and config.out_dir == str(tmp_path / "r")


@pytest.mark.parametrize("override, message", [
    ("augment.geometric.crop_size=[64, x]", "augment.geometric.crop_size[1]: expected an integer"),  # None default
    ("augment.geometric.resize_to=64", "augment.geometric.resize_to: expected a list"),
    ("data.val_max_samples=all", "data.val_max_samples: expected an integer"),
    ("optim.betas=[0.9]", "optim.betas: expected 2 items"),
    ("optim.betas=[0.9, fast]", "optim.betas[1]: expected a number"),
    ("optim.steps=2.5", "optim.steps: expected an integer"),
    ("tensorboard=yes please", "tensorboard: expected true or false"),
    ("model.options.chanels=8", "'model.options.chanels': not an option of model 'pwc'"),
    ("model.options.channels=many", "model.options.channels: expected an integer"),
    ("data.synthetic.sise=[8,8]", "unknown configuration key 'data.synthetic.sise'"),
    ("data.synthetic.size=[8]", "data.synthetic.size: expected 2 items"),
    ("optim.batch_size=0", "optim.batch_size: expected an integer >= 1"),
    ("optim.betas=[0.9, 1.5]", "optim.betas: expected two numbers in [0, 1)"),
    ("device=tpu", "device: expected auto, cpu, cuda, cuda:N or mps"),
    ("optim.schedule=cosine", "optim.schedule: expected 'constant' or 'exponential'"),
    ("loss.penalty=authors", "loss: penalty must be one of"),
    ("val_metrics=[]", "val_metrics: expected at least one metric"),
])
def test_mistakes_are_one_config_error_naming_the_key(override, message):
    with pytest.raises(ConfigError) as err:
        load_config("synthetic", overrides=[override])
    assert message in str(err.value) and "\n" not in str(err.value)


def test_free_form_sections_are_updated_not_replaced():
    cfg = load_config("synthetic", overrides=["model.options.level_dropout=0.0", "data.synthetic.size=[64, 64]"])
    assert cfg.model.options["channels"] == 16 and cfg.model.options["level_dropout"] == 0.0
    assert cfg.data.synthetic == {"size": [64, 64]}


@pytest.mark.parametrize("argv, names", [
    (["train", "--set", "optim.batch_size=0"], "optim.batch_size"),
    (["train", "--set", "device=tpu"], "device"),
    (["train", "--set", "model.options.foo=1"], "model.options.foo"),
    # a CUDA device this machine does not have, with or without a GPU: the line names it
    (["train", "--device", f"cuda:{__import__('torch').cuda.device_count() + 3}"], "cuda:"),
])
def test_cli_config_mistakes_are_one_line_exit_2(argv, names, capsys, tmp_path):
    assert main([*argv, "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert names in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_stage_2_presets_start_from_the_chairs_checkpoint_and_say_so_when_it_is_missing(tmp_path, capsys,
                                                                                       monkeypatch):
    """The protocol's chain (Section V-A): sintel and kitti start from where the chairs preset writes its best
    checkpoint. Without it, training stops before anything runs, with one line naming init_from and the way out;
    with it, the network starts from exactly those weights."""
    import torch

    from nccflow.models import build_model
    from nccflow.models.checkpoint import save_checkpoint
    from nccflow.training.config import preset
    from nccflow.training.trainer import Trainer

    monkeypatch.chdir(tmp_path)  # no runs/chairs/ here
    chairs_best = f"{preset('chairs').out_dir}/checkpoints/best.pt"
    for name in ("sintel", "kitti"):
        assert preset(name).init_from == chairs_best == "runs/chairs/checkpoints/best.pt"
    assert preset("chairs").init_from == ""
    argv = ["train", "--preset", "sintel", "--data", "synthetic:8:0", "--set", "data.val=", "--out",
            str(tmp_path / "sintel"), "--no-progress"]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "init_from: no checkpoint at runs/chairs/checkpoints/best.pt" in err
    assert "--preset chairs" in err and "init_from=PATH" in err
    # The chairs stage has run: the same command starts from its weights.
    cfg = load_config("kitti", overrides=["data.train=synthetic:8:0", "data.val=", f"out_dir={tmp_path / 'kitti'}"])
    torch.manual_seed(5)
    chairs = build_model(cfg.model.name, **cfg.model.options)
    save_checkpoint(tmp_path / chairs_best, cfg.model.name, cfg.model.options, chairs.state_dict())
    trainer = Trainer(cfg, progress=False)
    try:
        started = trainer.model.state_dict()
        assert all(torch.equal(started[k], v) for k, v in chairs.state_dict().items())
    finally:
        trainer.close()
