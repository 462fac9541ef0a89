"""Issue 13: adaptation to a clip (Estimator.adapt, infer --adapt) and the label-free figures of eval."""

import csv
import hashlib

import numpy as np
import pytest
import torch

from nccflow import load_estimator
from nccflow.cli.main import main
from nccflow.core.io import read_flow, write_image
from nccflow.data.synthetic import SyntheticConfig, render_pair
from nccflow.evaluation.labelfree import label_free_metrics

H, W = 64, 96


def _shifted_pair(shift: int = 3):
    """Frame 2 is frame 1 moved right by ``shift`` px: the true forward flow is (+shift, 0)."""
    rng = np.random.default_rng(0)
    base = torch.from_numpy(rng.random((1, 3, H // 4, (W + shift) // 4 + 2))).float()
    big = torch.nn.functional.interpolate(base, scale_factor=4, mode="bilinear", align_corners=False)
    image1 = big[..., : H, shift:shift + W].contiguous()
    image2 = big[..., : H, 0:W].contiguous()
    return image1, image2


def _uniform(u: float, v: float = 0.0):
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0], flow[:, 1] = u, v
    return flow


def test_the_true_flow_explains_the_pair_and_zero_flow_does_not():
    image1, image2 = _shifted_pair(3)
    # frame1(x) = big(x + 3) = frame2(x + 3): forward flow +3, backward -3
    right = label_free_metrics(image1, image2, _uniform(3.0), _uniform(-3.0))[0]
    zero = label_free_metrics(image1, image2, _uniform(0.0), _uniform(0.0))[0]
    assert right["photo"] < 0.5 and right["fb"] == pytest.approx(0.0, abs=1e-4)
    assert zero["photo"] > 10 * right["photo"] and zero["census"] > 3 * right["census"]
    assert right["occluded"] == pytest.approx(3 / W, abs=1e-6)  # the last 3 columns leave the frame
    assert zero["occluded"] == pytest.approx(0.0)
    assert right["crossings"] == 0 and right["blocked"] == 0


def test_inconsistent_flows_are_seen_as_such():
    image1, image2 = _shifted_pair(3)
    inconsistent = label_free_metrics(image1, image2, _uniform(3.0), _uniform(3.0))[0]
    assert inconsistent["fb"] == pytest.approx(6.0, abs=1e-4) and inconsistent["occluded"] > 0.9


def test_crossing_flow_is_counted():
    # even columns move down-right, odd ones down-left: p -> p + (0.55, 0.25) and its right neighbour
    # q -> q + (-0.55, 0.25) cross at x = 0.5 (small enough to pass the forward-backward check)
    flow = torch.zeros(1, 2, H, W)
    flow[:, 0, :, ::2], flow[:, 0, :, 1::2], flow[:, 1] = 0.55, -0.55, 0.25
    image1, image2 = _shifted_pair(0)
    figures = label_free_metrics(image1, image2, flow, -flow)[0]
    assert figures["occluded"] < 0.05 and figures["crossings"] > 100
    assert label_free_metrics(image1, image2, flow.abs(), -flow.abs())[0]["crossings"] == 0


def _clip(root, frames=3):
    """Frames of one synthetic scene: a, b, a (a pair and its reverse)."""
    sample = render_pair(1, SyntheticConfig(size=(H, W)))
    a, b = (sample["images"].permute(0, 2, 3, 1).numpy() * 255).round().astype(np.uint8)
    root.mkdir()
    paths = []
    for t, img in enumerate([a, b, a][:frames]):
        paths.append(root / f"f_{t}.png")
        write_image(paths[-1], img)
    return root, [a, b, a][:frames]


def test_adapt_returns_a_fine_tuned_copy_and_leaves_the_model_alone(tmp_path):
    _, frames = _clip(tmp_path / "clip")
    est = load_estimator("synthetic-cpu", device="cpu")
    before = {k: v.clone() for k, v in est.model.state_dict().items()}
    # guard=False: this test is about the copy (the guard's choice is tested in test_adapt.py)
    adapted = est.adapt(frames, steps=12, lr=1e-4, guard=False, progress=False)
    assert all(torch.equal(before[k], v) for k, v in est.model.state_dict().items())
    assert adapted.adapted["kept"] and set(adapted.adapted["before"]) == {"census", "photo", "fb", "occluded"}
    assert adapted.model is not est.model and adapted.max_side == est.max_side
    moved = [k for k, v in adapted.model.state_dict().items() if not torch.equal(before[k], v)]
    assert moved, "adaptation changed no weight"
    assert adapted.adapted["steps"] == 12 and adapted.adapted["pairs"] == 2
    assert adapted.adapted["objective_last"] < adapted.adapted["objective_first"]
    assert adapted.predict(frames[0], frames[1]).flow.shape == (H, W, 2)


def test_adapt_refuses_a_single_frame():
    est = load_estimator("synthetic-cpu", device="cpu")
    with pytest.raises(ValueError, match="at least two frames"):
        est.adapt([np.zeros((H, W, 3), np.uint8)], steps=1, progress=False)


def test_infer_adapt_on_a_folder_writes_flows_and_keeps_the_checkpoint(tmp_path, capsys):
    from nccflow.inference.estimator import SHIPPED_MODELS

    root, _ = _clip(tmp_path / "clip")
    digest = hashlib.sha256(SHIPPED_MODELS["synthetic-cpu"].file.read_bytes()).hexdigest()
    out = tmp_path / "out"
    assert main(["infer", str(root), "--adapt-steps", "4", "--out", str(out), "--checkpoint", "synthetic-cpu",
                 "--format", "flo", "--no-progress"]) == 0
    assert "adapted on 2 pair(s) for 4 steps" in capsys.readouterr().out
    assert read_flow(out / "f_0.flo")[0].shape == (H, W, 2) and (out / "f_1.flo").is_file()
    assert hashlib.sha256(SHIPPED_MODELS["synthetic-cpu"].file.read_bytes()).hexdigest() == digest


def test_eval_on_footage_reports_label_free_figures(tmp_path, capsys):
    root, _ = _clip(tmp_path / "clip")
    out = tmp_path / "ev"
    assert main(["eval", "--data", f"frames:{root}", "--out", str(out), "--checkpoint", "synthetic-cpu",
                 "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "| census | photo | fb | occluded | crossings | blocked |" in printed and "label-free" in printed
    (row,) = list(csv.DictReader(open(out / "results.csv")))
    assert row["aggregation"] == "label-free" and row["pairs"] == "2" and float(row["photo"]) >= 0
    assert row["epe"] == ""


def test_adapting_on_a_video_streams_it(tmp_path):
    pytest.importorskip("av")
    from nccflow.data import Video
    from nccflow.inference.adapt import pairs_from_frames

    from .helpers import write_moving_bar_video

    write_moving_bar_video(tmp_path / "v.mp4", frames=9)
    video = Video(tmp_path / "v.mp4")
    pairs = pairs_from_frames(video, max_pairs=3)
    assert len(pairs) == 3 and pairs[0].shape == (2, 3, 48, 64)
    assert video._frames is None  # never decoded whole
    assert torch.equal(pairs[-1], Video(tmp_path / "v.mp4")[7]["images"])  # the last pair of the clip


def test_adapt_and_label_free_eval_at_the_sintel_size(tmp_path, capsys):
    """The defaults at a real size: a 436x1024 pair (the default's working size, 164x384, is not a multiple of the
    network's 32: it is padded), adapted with the default configuration for one step, then evaluated label-free by the CLI."""
    rng = np.random.default_rng(0)
    base = np.kron(rng.integers(0, 256, (56, 132, 3)), np.ones((8, 8, 1))).astype(np.uint8)
    root = tmp_path / "sintel-size"
    root.mkdir()
    frames = [base[:436, 2 * t:2 * t + 1024] for t in range(2)]
    for t, f in enumerate(frames):
        write_image(root / f"frame_{t}.png", f)
    est = load_estimator("footage-cpu", device="cpu")
    adapted = est.adapt(frames, steps=1, progress=False)
    # the default's final pass: a longer side of 384 (max_side), 164x384 padded to 192x384
    assert adapted.adapted["network_size"] == list(est.fit(436, 1024).network_size) == [192, 384]
    assert adapted.predict(*frames).flow.shape == (436, 1024, 2)
    assert main(["eval", "--data", f"frames:{root}", "--out", str(tmp_path / "ev"), "--no-progress"]) == 0
    (row,) = list(csv.DictReader(open(tmp_path / "ev" / "results.csv")))
    assert row["resolution"] == "native, longer side at most 384 px" and "footage-cpu" in row["checkpoint"]
    assert 0 <= float(row["occluded"]) < 1 and float(row["census"]) > 0
