"""End-to-end tests of the nccflow command line on tiny synthetic data."""

import csv
import json
import os

import numpy as np
import pytest
import torch

from nccflow.cli.main import main
from nccflow.core.io import read_flow, write_image
from nccflow.models import build_model
from nccflow.models.checkpoint import load_checkpoint, save_checkpoint
from nccflow.training.config import ConfigError, load_config

from .helpers import write_moving_bar_video

TINY = ["--set", "data.synthetic.size=[64,64]", "--set", "data.train=synthetic:16:0", "--set", "data.val=synthetic:2:9",
        "--set", "data.workers=0", "--set", "log_every=1", "--set", "tensorboard=false", "--set", "model.options.level_dropout=0.0",
        "--no-progress"]


def _metrics(path):
    return [json.loads(line) for line in (path / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    assert main(["train", "--steps", "4", "--out", str(out), "--set", "val_every=2", "--set", "checkpoint_every=2", *TINY]) == 0
    return out


def test_train_writes_checkpoints_metrics_and_config(trained):
    ckpts = sorted((trained / "checkpoints").glob("step_*.pt"))
    assert [c.name for c in ckpts] == ["step_00000002.pt", "step_00000004.pt"]
    assert (trained / "checkpoints" / "best.pt").is_file()
    data = load_checkpoint(ckpts[-1])
    assert data["step"] == 4 and data["config"]["optim"]["steps"] == 4 and "optimizer" in data and "rng" in data
    records = _metrics(trained)
    assert any("val" in r and r["val"]["synthetic"]["epe"] > 0 for r in records) and any("census" in r for r in records)


def test_eval_prints_table_and_writes_json_csv(trained, tmp_path, samples):
    ckpt = trained / "checkpoints" / "best.pt"
    out = tmp_path / "eval"
    assert main(["eval", "--checkpoint", str(ckpt), "--data", "synthetic:3:5", "--data",
                 f"sintel-clean:{samples}/Sintel:training", "--out", str(out), "--write-flow", str(tmp_path / "flows"),
                 "--no-progress"]) == 0
    results = json.loads((out / "results.json").read_text())
    sintel = results[f"sintel-clean:{samples}/Sintel:training"]
    assert sintel["count"] == 1 and sintel["image"]["epe_occ"] > 0 and "s40+" in sintel["pixel"]
    assert (out / "results.csv").read_text().count("\n") == 5
    assert list((tmp_path / "flows").rglob("*.flo"))


EVAL_PRECISION_MUTATION = ("src/nccflow/cli/main.py, build_parser: the eval parser's `common(p, precision=\"benchmark\")` "
                           "-> `common(p)` (--precision defaults to auto again)")


def test_eval_is_float32_unless_asked_and_every_output_says_which_inference(tmp_path, capsys, monkeypatch):
    """On a machine with bfloat16 in hardware (simulated: ``auto`` would pick bfloat16 there), ``nccflow eval``'s
    figures are float32 unless ``--precision`` asks otherwise, and the printed notes, results.json and results.csv
    each name the inference: the network alone, one pass at the checkpoint's training size, and the precision.
    Other commands keep ``auto``. Fails on ``EVAL_PRECISION_MUTATION``."""
    import nccflow.core.precision as precision
    from nccflow.cli.main import build_parser

    monkeypatch.setattr(precision, "fast_bfloat16", lambda device: True)
    tiny = dict(channels=8, decoder_widths=(16, 16, 8, 8, 8), refine_widths=(16, 16, 8, 8, 8, 8))
    ckpt = save_checkpoint(tmp_path / "m.pt", "pwc", tiny, build_model("pwc", **tiny).state_dict(), step=3,
                           config={"augment": {"geometric": {"resize_to": [64, 96]}}})
    for run, (flag, expected) in enumerate((([], "float32"), (["--precision", "auto"], "bfloat16"),
                                            (["--precision", "bfloat16"], "bfloat16"))):
        out = tmp_path / f"eval{run}"
        assert main(["eval", "--checkpoint", str(ckpt), "--data", "synthetic:2:5", "--out", str(out), "--device",
                     "cpu", "--no-progress", *flag]) == 0
        label = f"network alone, one pass at 64x96, {expected}"
        printed = capsys.readouterr().out
        assert f"inference: {label}" in printed and f"precision: {expected}" in printed, printed
        result = json.loads((out / "results.json").read_text())["synthetic:2:5"]
        assert result["precision"] == expected and result["settings"]["precision"] == expected
        assert result["inference"] == label
        rows = list(csv.DictReader(open(out / "results.csv")))
        assert len(rows) == 2 and all(r["precision"] == expected and r["inference"] == label for r in rows)
    assert build_parser().parse_args(["submit", "sintel", "--data", "d", "--out", "o"]).precision == "float32"
    assert build_parser().parse_args(["infer", "a", "b", "--out", "o"]).precision == "auto"


def test_inference_label_names_the_pipeline():
    """The shipped default's settings read as a pipeline with each of its stages; switching them all off reads as
    the network alone."""
    from nccflow.evaluation.evaluate import inference_label
    from nccflow.inference.shipped import SHIPPED_MODELS

    settings = dict(SHIPPED_MODELS["footage-cpu"].inference, precision="float32")
    assert inference_label(settings) == ("pipeline: passes at 192 px then at a longer side of at most 384 px, starts "
                                         "zero+global, + dis+homography chosen per pixel, variational refinement; "
                                         "float32")
    alone = dict(settings, coarse_to_fine=[], starts=["zero"], classical=[], refine=False, fuse=True)
    assert inference_label(alone) == "network alone, one pass at a longer side of at most 384 px, float32"
    assert inference_label({"size": [448, 1024], "precision": "bfloat16", "starts": ["zero", "global"]}) == \
        "pipeline: one pass at 448x1024, starts zero+global; bfloat16"


def test_infer_pair_folder_video_and_no_overwrite(trained, tmp_path, capsys):
    ckpt = str(trained / "checkpoints" / "best.pt")
    rng = np.random.default_rng(0)
    frames = tmp_path / "frames"
    frames.mkdir()
    for t in range(3):
        write_image(frames / f"f_{t}.png", (rng.random((40, 50, 3)) * 255).astype(np.uint8))
    out = tmp_path / "pair"
    assert main(["infer", str(frames / "f_0.png"), str(frames / "f_1.png"), "--checkpoint", ckpt, "--out", str(out),
                 "--format", "flo,kitti", "--format", "color", "--occlusion", "--no-progress"]) == 0
    flow, _ = read_flow(out / "f_0.flo")
    assert flow.shape == (40, 50, 2)
    assert {p.name for p in out.iterdir() if p.name != ".nccflow-outputs.jsonl"} == {
        "f_0.flo", "f_0_kitti.png", "f_0_flow.png", "f_0_visible.png"}
    before = (out / "f_0.flo").read_bytes()
    assert main(["infer", str(frames / "f_0.png"), str(frames / "f_1.png"), "--checkpoint", ckpt, "--out", str(out),
                 "--format", "flo", "--no-progress"]) == 2
    assert "overwrite" in capsys.readouterr().err and (out / "f_0.flo").read_bytes() == before
    assert main(["infer", str(frames), "--checkpoint", ckpt, "--out", str(tmp_path / "folder"), "--no-progress"]) == 0
    assert len(list((tmp_path / "folder").glob("*.flo"))) == 2
    pytest.importorskip("av")
    video = tmp_path / "clip.mp4"
    write_moving_bar_video(video, frames=3, step=5)
    assert main(["infer", str(video), "--checkpoint", ckpt, "--out", str(tmp_path / "video"), "--no-progress"]) == 0
    assert len(list((tmp_path / "video").glob("*.flo"))) == 2



def test_flags_are_named_alike_across_commands(trained, tmp_path, capsys):
    """--adapt is a flag (its steps are --adapt-steps), so the images after it stay inputs; datasets are --data in
    train, eval and submit; the earlier spellings still work with a one-line note."""
    ckpt = str(trained / "checkpoints" / "best.pt")
    rng = np.random.default_rng(1)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    base = (rng.random((48, 64, 3)) * 255).astype(np.uint8)
    write_image(a, base)
    write_image(b, np.roll(base, 2, axis=1))
    out = tmp_path / "adapted"
    assert main(["infer", "--adapt", str(a), str(b), "--checkpoint", ckpt, "--out", str(out), "--no-progress"]) == 0
    assert "adapted on 1 pair(s) for 24 steps" in capsys.readouterr().out
    assert read_flow(out / "a.flo")[0].shape == (48, 64, 2)
    assert main(["eval", "--checkpoint", ckpt, "--dataset", "synthetic:1:5", "--out", str(tmp_path / "e"),
                 "--no-progress"]) == 0
    assert "--dataset is now --data" in capsys.readouterr().err
    # footage-cpu's settings: no fusion, refined, DIS a candidate; the flags change them
    both, margins = ["dis", "homography"], [0.4, 0.15]
    for flag, fused, refined, dis, colour in ((["--fuse"], True, True, both, 0.03),
                                              (["--no-fuse", "--no-refine", "--classical", "none", "--colour-weight",
                                                "0"], False, False, [], 0.0),
                                              (["--classical", " dis", "--homography-margins", "0,0"], False, True,
                                               ["dis"], 0.03),
                                              (["--no-dis", "--homography-margins", "0.5, 0.1"], False, True, [],
                                               0.03),  # --no-dis: 0.5.0's spelling
                                              ([], False, True, both, 0.03)):
        folder = tmp_path / f"fuse{len(flag)}{fused}{refined}{len(dis)}"
        assert main(["eval", "--data", "synthetic:1:5", "--out", str(folder), "--no-progress", *flag]) == 0
        assert ("nccflow: note: --no-dis is now --classical none" in capsys.readouterr().err) == ("--no-dis" in flag)
        settings = json.loads((folder / "results.json").read_text())["synthetic:1:5"]["settings"]
        assert settings["fuse"] is fused and settings["refine"] is refined, settings
        assert settings["classical"] == dis, settings
        rows = list(csv.DictReader(open(folder / "results.csv")))
        assert rows and all(json.loads(r["settings"]) == settings for r in rows)
        assert settings["starts"] == ["zero", "global"] and settings["max_side"] == 384, settings
        assert settings["colour_weight"] == colour, settings
        given = flag[flag.index("--homography-margins") + 1] if "--homography-margins" in flag else None
        assert settings["homography_margins"] == ([float(t) for t in given.split(",")] if given else margins)
    with pytest.raises(SystemExit) as done:
        main(["eval", "--checkpoint", ckpt, "--out", str(tmp_path / "e2")])
    assert done.value.code == 2
    assert capsys.readouterr().err.strip() == "nccflow: error: eval: the argument --data is required"

def test_infer_bad_inputs(trained, tmp_path, capsys):
    ckpt = str(trained / "checkpoints" / "best.pt")
    (tmp_path / "bad.png").write_bytes(b"nope")
    write_image(tmp_path / "a.png", np.zeros((10, 10, 3), np.uint8))
    write_image(tmp_path / "b.png", np.zeros((12, 10, 3), np.uint8))
    (tmp_path / "empty").mkdir()
    (tmp_path / "junk.pt").write_bytes(b"junk")
    cases = [
        ([str(tmp_path / "bad.png"), str(tmp_path / "a.png"), "--checkpoint", ckpt], "bad.png"),
        ([str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--checkpoint", ckpt], "differ in size"),
        ([str(tmp_path / "empty"), "--checkpoint", ckpt], "empty"),
        ([str(tmp_path / "a.png"), str(tmp_path / "a.png"), "--checkpoint", str(tmp_path / "junk.pt")], "junk.pt"),
        ([str(tmp_path / "missing.png"), str(tmp_path / "a.png"), "--checkpoint", ckpt], "missing.png"),
    ]
    for args, message in cases:
        assert main(["infer", *args, "--out", str(tmp_path / "o"), "--no-progress"]) == 2
        assert message in capsys.readouterr().err


def test_export_onnx_program_and_torchscript(trained, tmp_path, capsys):
    pytest.importorskip("onnx")
    ckpt = str(trained / "checkpoints" / "best.pt")
    assert main(["export", "--checkpoint", ckpt, "--out", str(tmp_path / "model"), "--size", "64", "96",
                 "--format", "onnx,program,torchscript", "--device", "cpu"]) == 0
    text = capsys.readouterr().out
    assert all((tmp_path / f"model{s}").is_file() for s in (".onnx", ".pt2", ".ts"))
    assert "torch.export" in text.split("onnx:")[1].splitlines()[0]  # onnxscript is a dev dependency
    diffs = [float(line.split("random pair: ")[1].split()[0]) for line in text.splitlines() if "random pair" in line
             and "not installed" not in line]
    assert len(diffs) == 3
    assert diffs and max(diffs) < 1e-3


def test_config_errors_and_presets(tmp_path):
    with pytest.raises(ConfigError, match="unknown configuration key 'optim.lrr'"):
        load_config("synthetic", overrides=["optim.lrr=1"])
    with pytest.raises(ConfigError, match="unknown preset"):
        load_config("imagenet")
    with pytest.raises(ConfigError, match="optim.lr: expected a number"):
        load_config("synthetic", overrides=["optim.lr=fast"])
    kitti = load_config("kitti")
    assert kitti.loss.occlusion == "brox" and kitti.loss.smooth_order == 2 and kitti.loss.smooth == 2.0
    chairs = load_config("chairs")
    assert chairs.optim.schedule == "constant" and chairs.augment.geometric.resize_to == (384, 512)
    sintel = load_config("sintel")
    assert sintel.optim.schedule == "exponential" and sintel.data.train.startswith("sintel:")
    (tmp_path / "c.yaml").write_text("preset: kitti\noptim:\n  lr: 0.0002\nloss:\n  penalty: released\n")
    cfg = load_config(None, tmp_path / "c.yaml", ["optim.steps=7"])
    assert cfg.optim.lr == 2e-4 and cfg.loss.penalty == "released" and cfg.optim.steps == 7 and cfg.loss.occlusion == "brox"


def test_non_finite_loss_stops_and_keeps_checkpoints(trained, tmp_path, monkeypatch, capsys):
    import shutil

    import nccflow.losses.objective as objective

    run = tmp_path / "run"
    shutil.copytree(trained, run)
    before = {p.name: p.read_bytes() for p in (run / "checkpoints").glob("*.pt")}
    monkeypatch.setattr(objective, "smoothness_loss", lambda *a, **k: torch.tensor(float("nan")))
    code = main(["train", "--steps", "8", "--out", str(run), "--resume", "--set", "val_every=0", *TINY])
    err = capsys.readouterr().err
    assert code == 2 and "non-finite loss at step 4: smooth" in err and "step_00000004.pt" in err
    after = {p.name: p.read_bytes() for p in (run / "checkpoints").glob("*.pt")}
    assert after == before


def test_checkpoint_is_data_only(tmp_path):
    # A pickle that would run code must be refused by weights_only loading.
    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned",))

    torch.save({"format": "nccflow-checkpoint", "payload": Evil()}, tmp_path / "evil.pt")
    from nccflow.models.checkpoint import CheckpointError

    with pytest.raises(CheckpointError, match="evil.pt"):
        load_checkpoint(tmp_path / "evil.pt")


def test_version_and_help(capsys):
    """``--version`` prints exactly "nccflow X.Y.Z" (exit 0), X.Y.Z being the version of pyproject.toml, of the
    installed distribution's metadata and of ``nccflow.__version__``."""
    import importlib.metadata
    import re
    from pathlib import Path

    import nccflow

    with pytest.raises(SystemExit) as done:
        main(["--version"])
    assert done.value.code == 0
    pyproject = (Path(__file__).resolve().parents[1] / "pyproject.toml").read_text()
    declared = re.search(r'^version = "(\d+\.\d+\.\d+)"$', pyproject, re.M).group(1)
    assert capsys.readouterr().out == f"nccflow {declared}\n"
    assert nccflow.__version__ == declared == importlib.metadata.version("nccflow")


def test_save_checkpoint_is_atomic(tmp_path, monkeypatch):
    model = build_model("pwc", channels=8, decoder_widths=(8, 8, 8, 8, 8), refine_widths=(8,) * 6)
    path = save_checkpoint(tmp_path / "c.pt", "pwc", {}, model.state_dict())
    good = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(torch, "save", boom)
    with pytest.raises(OSError):
        save_checkpoint(tmp_path / "c.pt", "pwc", {}, model.state_dict())
    assert path.read_bytes() == good and not list(tmp_path.glob(".c.pt.*"))


def test_ctrl_c_saves_a_checkpoint_and_exits_cleanly(tmp_path, monkeypatch):
    import nccflow.training.trainer as training

    calls = {"n": 0}
    real = training.UnsupervisedObjective.__call__

    def interrupt_at_third_step(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(training.UnsupervisedObjective, "__call__", interrupt_at_third_step)
    out = tmp_path / "run"
    code = main(["train", "--steps", "10", "--out", str(out), "--set", "val_every=0", "--set", "checkpoint_every=0",
                 *TINY])
    assert code == 130
    data = load_checkpoint(out / "checkpoints" / "step_00000002.pt")
    assert data["step"] == 2 and "optimizer" in data


def test_submission_writers_follow_server_layouts(trained, tmp_path):
    rng = np.random.default_rng(1)
    for p in ("clean", "final"):
        d = tmp_path / "Sintel" / "test" / p / "ambush_1"
        d.mkdir(parents=True)
        for t in (1, 2, 3):
            write_image(d / f"frame_{t:04d}.png", (rng.random((32, 48, 3)) * 255).astype(np.uint8))
    k = tmp_path / "KITTI" / "testing" / "image_2"
    k.mkdir(parents=True)
    for t in (10, 11):
        write_image(k / f"000007_{t}.png", (rng.random((32, 48, 3)) * 255).astype(np.uint8))
    ckpt = str(trained / "checkpoints" / "best.pt")
    assert main(["submit", "sintel", "--data", str(tmp_path / "Sintel"), "--out", str(tmp_path / "sub"),
                 "--checkpoint", ckpt, "--no-progress"]) == 0
    names = sorted(str(p.relative_to(tmp_path / "sub")) for p in (tmp_path / "sub").rglob("*.flo"))
    assert names == [f"{p}/ambush_1/frame_{t:04d}.flo" for p in ("clean", "final") for t in (1, 2)]
    assert main(["submit", "kitti2015", "--data", str(tmp_path / "KITTI"), "--out", str(tmp_path / "ksub"),
                 "--checkpoint", ckpt, "--no-progress"]) == 0
    flow, valid = read_flow(tmp_path / "ksub" / "flow" / "000007_10.png")
    assert flow.shape == (32, 48, 2) and valid.all()
