"""Configuration accepts what people type and refuses the rest with one line naming the key (issue 11.3)."""

import dataclasses
from pathlib import Path

import pytest
import yaml

from nccflow.cli.main import main
from nccflow.models.checkpoint import load_checkpoint
from nccflow.training.config import ConfigError, config_from_dict, dotted_items, load_config, parse_config, preset

ROOT = Path(__file__).resolve().parents[1]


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
    ("data.synthetic.size=[64, -64]", "data.synthetic.size: expected two integers (H, W) in [16, 8192]"),
    ("data.synthetic.size=[100000, 100000]", "data.synthetic.size: expected two integers (H, W) in [16, 8192]"),
    ("data.synthetic.num_objects=[5, 2]", "data.synthetic.num_objects: expected two integers 0 <= min <= max"),
    ("data.synthetic.object_size=[0, 0.3]", "data.synthetic.object_size: expected two fractions"),
    ("data.synthetic.max_motion=-0.1", "data.synthetic.max_motion: expected a number >= 0"),
    ("data.synthetic.procedural_fraction=2", "data.synthetic.procedural_fraction: expected a probability"),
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


def test_one_parse_gives_the_frozen_config_and_the_keys_the_user_set(tmp_path):
    """YAML (with its own preset), typed updates and overrides in one pass: the keys set through each of them,
    whatever their values; every section of the result frozen, and the presets themselves untouched."""
    (tmp_path / "c.yaml").write_text("preset: synthetic\noptim:\n  lr: 3e-4\nmodel:\n  options:\n    channels: 8\n")
    overrides, updates = ["loss.smooth=3", "data.val=", "out_dir=runs/synthetic"], {"optim.steps": 10, "seed": 4}
    parsed = parse_config("kitti", tmp_path / "c.yaml", overrides, updates)
    assert parsed.requested == {"optim.lr", "model.options.channels", "loss.smooth", "data.val", "out_dir",
                                "optim.steps", "seed"}
    assert isinstance(parsed.requested, frozenset)
    cfg = parsed.config
    assert (cfg.optim.lr, cfg.model.options["channels"], cfg.loss.smooth, cfg.data.val, cfg.optim.steps,
            cfg.seed) == (3e-4, 8, 3.0, "", 10, 4)
    assert cfg.data.train == preset("synthetic").data.train  # the YAML's preset, not the argument's
    assert load_config("kitti", tmp_path / "c.yaml", overrides, updates) == cfg
    sections = [parsed, cfg, cfg.model, cfg.data, cfg.data.footage, cfg.augment, cfg.augment.geometric,
                cfg.augment.photometric_options, cfg.optim]
    for section in sections:
        name = dataclasses.fields(section)[0].name
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(section, name, getattr(section, name))
    assert preset("synthetic").optim.lr == 2e-4 and preset("synthetic").model.options["channels"] == 16


def test_the_selfsup_start_is_resolved_at_parse_and_the_fraction_wins():
    """``selfsup_start_fraction`` sets ``loss.selfsup_start_step`` in the parsed configuration; a start step
    given beside a fraction is replaced, and counts only with the fraction set to null."""
    cfg = load_config("synthetic", overrides=["optim.steps=10"])
    assert cfg.selfsup_start_fraction == 0.5 and cfg.loss.selfsup_start_step == 5
    assert load_config("synthetic", overrides=["optim.steps=10", "loss.selfsup_start_step=7"]).loss.selfsup_start_step == 5
    assert load_config("synthetic", overrides=["optim.steps=10", "loss.selfsup_start_step=7",
                                               "selfsup_start_fraction=null"]).loss.selfsup_start_step == 7
    assert load_config("footage", updates={"optim.steps": 10}).loss.selfsup_start_step == 7
    assert load_config("sintel").loss.selfsup_start_step == 100_000  # no fraction: the preset's own step
    assert preset("synthetic").loss.selfsup_start_step == 0  # the preset as defined; parsing resolves it


def test_a_resumed_run_resolves_the_selfsup_start_with_its_length(tmp_path, caplog):
    """A resumed run with another ``--steps`` starts self-supervision at the fraction of the new length; without
    ``optim.steps`` among the requested keys it keeps its stored length; without a fraction, its stored step.
    The start it derives is no requested change to report as ignored."""
    from nccflow.training.trainer import Trainer

    def tiny(folder, *more):
        return ["data.synthetic.size=[64,64]", "data.train=synthetic:8:0", "data.val=", "data.workers=0",
                "tensorboard=false", f"out_dir={tmp_path / folder}", *more]

    for folder, more, start in (("fraction", [], 2), ("step", ["selfsup_start_fraction=null",
                                                                "loss.selfsup_start_step=3"], 3)):
        first = load_config("synthetic", overrides=tiny(folder, "optim.steps=4", *more))
        with Trainer(first, progress=False) as trainer:
            assert trainer.run(max_steps=1).step == 1
        stored = load_checkpoint(tmp_path / folder / "checkpoints" / "step_00000001.pt")["config"]
        assert stored["optim"]["steps"] == 4 and stored["loss"]["selfsup_start_step"] == start
        longer = parse_config("synthetic", overrides=tiny(folder, "optim.steps=10", *more))
        with Trainer(longer.config, resume=True, progress=False, requested=longer.requested) as trainer:
            assert trainer.config.optim.steps == 10
            assert trainer.config.loss.selfsup_start_step == (5 if folder == "fraction" else 3)
        with Trainer(longer.config, resume=True, progress=False) as trainer:  # no keys: every difference counts
            assert trainer.config.loss.selfsup_start_step == (5 if folder == "fraction" else 3)
        assert "ignored" not in caplog.text and "from 4 to 10 steps" in caplog.text
        same = parse_config("synthetic", overrides=tiny(folder, *more))
        with Trainer(same.config, resume=True, progress=False, requested=same.requested) as trainer:
            assert trainer.config.optim.steps == 4 and trainer.config.loss.selfsup_start_step == start
        assert same.config.optim.steps == 3000  # the caller's configuration is left as it was


@pytest.mark.parametrize("path", sorted((ROOT / "configs").glob("*.yaml")), ids=lambda p: p.name)
def test_recipe_files_set_only_what_differs_from_their_preset(path):
    """Each recipe names its preset, parses, and every key it sets has another value than the preset's (as
    parsed, derived values resolved): a recipe restating its preset could drift from it unseen."""
    raw = yaml.safe_load(path.read_text())
    assert isinstance(raw, dict) and raw.get("preset"), f"{path.name}: names no preset"
    parsed = parse_config(None, path)
    ours, theirs = dotted_items(parsed.config), dotted_items(parse_config(raw["preset"]).config)

    def under(items, key):
        return {k: v for k, v in items.items() if k == key or k.startswith(key + ".")}

    same = sorted(key for key in parsed.requested if under(ours, key) == under(theirs, key))
    assert not same, f"{path.name} restates its preset's {', '.join(same)}"


@pytest.mark.parametrize("path", sorted((ROOT / "src" / "nccflow" / "weights").glob("*.pt")), ids=lambda p: p.name)
def test_shipped_checkpoints_configs_read_back(path):
    """The configuration stored in a shipped checkpoint reads back as a frozen :class:`TrainConfig` with every stored
    value (keys added since it was written take their defaults)."""
    stored = load_checkpoint(path)["config"]
    cfg = config_from_dict(stored)
    parsed = dotted_items(cfg)
    assert {k: parsed.get(k) for k in dotted_items(stored)} == dotted_items(stored)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.seed = 1
