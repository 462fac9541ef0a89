import math

import flow_vis
import numpy as np
import pytest
import torch

from nccflow.core.metrics import MetricAggregator, flow_metrics
from nccflow.core.viz import epe_to_rgb, flow_to_rgb, make_panel, write_panel


def test_reference_colours():
    flow = np.array([[[1, 0], [0, 1], [-1, 0], [0, -1]]], np.float32)
    rgb = flow_to_rgb(flow, max_radius=1.0)
    # Hand-computed from the wheel: right -> angle -pi -> RY 0 (255, 0, 0); down -> between RY 13 and 14;
    # left -> CB 2.
    assert rgb[0, 0].tolist() == [255, 0, 0]
    assert rgb[0, 1].tolist()[0] == 255 and 225 <= rgb[0, 1, 1] <= 232 and rgb[0, 1, 2] == 0
    assert rgb[0, 2].tolist() == [0, 209, 255]
    assert rgb[0, 3, 2] == 255 and rgb[0, 3, 1] == 0  # up is blue-violet


def test_zero_flow_white_invalid_black():
    rgb = flow_to_rgb(np.zeros((2, 2, 2)), valid=np.array([[1, 0], [1, 1]], bool), max_radius=1)
    assert rgb[0, 0].tolist() == [255, 255, 255] and rgb[0, 1].tolist() == [0, 0, 0]


@pytest.mark.parametrize("seed", [0, 1])
def test_agrees_with_flow_vis_reference(seed):
    flow = np.random.default_rng(seed).normal(size=(40, 50, 2)) * 5
    ours = flow_to_rgb(flow).astype(int)
    ref = flow_vis.flow_to_color(flow).astype(int)
    assert np.abs(ours - ref).max() <= 1


def test_saturation_beyond_max_radius_is_dimmed():
    rgb = flow_to_rgb(np.array([[[2.0, 0.0]]]), max_radius=1.0)
    assert rgb[0, 0].tolist() == [191, 0, 0]  # 0.75 * (255, 0, 0)


def test_epe_map_and_panel(tmp_path):
    gt = np.zeros((3, 4, 2))
    pred = gt.copy()
    pred[0, 0] = (10, 0)
    err = epe_to_rgb(pred, gt)
    assert err[0, 0].tolist() == [255, 255, 255] and err[1, 1].tolist() == [0, 0, 0]
    img = np.zeros((3, 4, 3), np.uint8)
    assert make_panel(img, pred, gt).shape == (3, 16, 3)
    assert make_panel(img, torch.zeros(2, 3, 4)).shape == (3, 8, 3)
    write_panel(tmp_path / "p.png", img, pred, gt)
    assert (tmp_path / "p.png").stat().st_size > 0


def test_metrics_hand_computed():
    gt = np.zeros((2, 2, 2))
    gt[..., 0] = 100.0
    pred = gt.copy()
    pred[0, 0, 0] += 0.5  # epe 0.5
    pred[0, 1, 1] += 2.0  # epe 2
    pred[1, 0, 0] += 4.0  # epe 4 < 5 % of 100 -> not an outlier
    pred[1, 1, 1] += 6.0  # epe 6 > 3 and > 5 -> outlier
    m = flow_metrics(pred, gt)
    assert m["epe"] == pytest.approx(3.125)
    assert m["flall"] == pytest.approx(25.0)
    assert m["px1"] == 25.0 and m["px3"] == 50.0 and m["px5"] == 75.0  # percent, as flall
    assert m["s40+"] == pytest.approx(3.125) and math.isnan(m["s0-10"])


def test_metrics_masks_and_torch():
    gt = np.zeros((1, 2, 2, 2))
    pred = np.zeros((1, 2, 2, 2))
    pred[0, 0, 0, 0] = 4.0  # epe 4, |gt| = 0 -> outlier
    valid = np.array([[[True, True], [True, False]]])
    noc = np.array([[[False, True], [True, True]]])
    m = flow_metrics(pred, gt, valid, noc)
    assert m["epe"] == pytest.approx(4 / 3) and m["flall"] == pytest.approx(100 / 3)
    assert m["epe_noc"] == 0.0 and m["epe_occ"] == pytest.approx(4.0)
    t = flow_metrics(torch.from_numpy(pred).permute(0, 3, 1, 2), torch.from_numpy(gt).permute(0, 3, 1, 2),
                     torch.from_numpy(valid), torch.from_numpy(noc))
    assert t == pytest.approx(m, nan_ok=True)


def test_per_image_versus_pooled():
    agg = MetricAggregator()
    gt = np.zeros((1, 4, 2))
    agg.update(np.full((1, 4, 2), [1.0, 0.0]), gt)  # 4 px of epe 1
    agg.update(np.full((1, 1, 2), [3.0, 0.0]), np.zeros((1, 1, 2)))  # 1 px of epe 3
    assert agg.compute("image")["epe"] == pytest.approx(2.0)
    assert agg.compute("pixel")["epe"] == pytest.approx(7 / 5)
    with pytest.raises(ValueError, match="aggregation"):
        agg.compute("mean")


def test_shape_errors():
    with pytest.raises(ValueError, match="same shape"):
        flow_metrics(np.zeros((2, 2, 2)), np.zeros((3, 2, 2)))
    with pytest.raises(ValueError, match="pred"):
        flow_metrics(np.zeros((2, 2, 3)), np.zeros((2, 2, 3)))


UNIT_MUTATIONS = (
    "src/nccflow/core/metrics.py, _pixel_sums: `100.0 * float((err[sel] < t).sum())` -> `float((err[sel] < t).sum())` "
    "(px1/px3/px5 as fractions again)",
    "src/nccflow/evaluation/evaluate.py, _cell: `return f\"{v:.3f}\"` -> `return f\"{100 * v:.3f}\"` (the table "
    "scaling the stored percentages a second time, as it did the fractions)",
)


def test_results_json_keeps_px_and_flall_in_one_unit(tmp_path):
    """Zero flow against a ground truth of 0.5 px on half the pixels and 10 px on the other half: 50 % of the
    pixels are within 1, 3 and 5 px and 50 % are KITTI outliers, so px1, px3, px5 and flall are all 50 (percent)
    in results.json, results.csv and the printed table, per image and pixel-pooled. Fails on ``UNIT_MUTATIONS``."""
    import csv
    import json

    from nccflow.evaluation.evaluate import evaluate, format_table, write_results, zero_flow_estimator

    gt = torch.zeros(2, 2, 2)
    gt[0, 0], gt[0, 1] = 0.5, 10.0

    class Pairs(torch.utils.data.Dataset):
        def __len__(self):
            return 1

        def __getitem__(self, i):
            return {"images": torch.zeros(2, 3, 2, 2), "flow": gt, "valid": torch.ones(2, 2, dtype=torch.bool)}

    results = {"pairs": evaluate(zero_flow_estimator(), Pairs(), progress=False)}
    write_results(results, tmp_path / "results.json", tmp_path / "results.csv")
    stored = json.loads((tmp_path / "results.json").read_text())["pairs"]
    for agg in ("image", "pixel"):
        assert [stored[agg][k] for k in ("px1", "px3", "px5", "flall")] == [50.0] * 4, stored[agg]
    rows = list(csv.DictReader(open(tmp_path / "results.csv")))
    assert len(rows) == 2 and all(float(r[k]) == 50.0 for r in rows for k in ("px1", "px3", "px5", "flall"))
    row = next(line for line in format_table(results).splitlines() if line.startswith("| pairs | per-image"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells.count("50.000") == 4, row


def test_per_pair_geometric_mean_epe():
    """Zero flow on three pairs whose ground truth is 1, 4 and 16 px everywhere: mean EPE 7, geometric mean 4 (a
    pair of EPE 0 counts at the 1e-3 px floor, not as log 0)."""
    from nccflow.evaluation.evaluate import evaluate, geometric_mean_epe, zero_flow_estimator

    class Pairs(torch.utils.data.Dataset):
        def __len__(self):
            return 3

        def __getitem__(self, i):
            flow = torch.zeros(2, 3, 5)
            flow[0] = 4.0**i
            return {"images": torch.zeros(2, 3, 3, 5), "flow": flow, "valid": torch.ones(3, 5, dtype=torch.bool)}

    image = evaluate(zero_flow_estimator(), Pairs(), progress=False)["image"]
    assert image["epe"] == pytest.approx(7.0) and image["epe_geomean"] == pytest.approx(4.0)
    assert geometric_mean_epe([{"epe": 0.0}, {"epe": 1000.0}]) == pytest.approx(1.0)
    assert math.isnan(geometric_mean_epe([{"photo": 3.0}]))
