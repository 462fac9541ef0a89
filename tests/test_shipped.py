"""Every shipped model's entry (nccflow.inference.shipped) against its file, its committed evidence and its model card."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import nccflow
from nccflow.inference.shipped import DEFAULT_MODEL, SHIPPED_MODELS, describe_settings
from nccflow.models.checkpoint import load_checkpoint, model_from_checkpoint

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_entry_matches_its_file(name):
    entry = SHIPPED_MODELS[name]
    data = load_checkpoint(entry.file)
    model = model_from_checkpoint(data, entry.file)
    assert sum(p.numel() for p in model.parameters()) == entry.parameters
    geometric = data["config"]["augment"]["geometric"]
    trained = geometric.get("crop_size") or data["config"]["data"]["synthetic"]["size"]
    assert tuple(trained) == entry.train_size
    assert entry.file.stat().st_size <= 20 * 2**20
    assert (ROOT / entry.recipe).is_file()


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_default_inference_path_is_the_documented_setting(name):
    """load_estimator runs a shipped model exactly with its entry's settings, and its model card states them."""
    entry = SHIPPED_MODELS[name]
    est = nccflow.load_estimator(name, device="cpu")
    for key, default in (("coarse_to_fine", []), ("fuse", False), ("max_side", None), ("starts", ["zero"]),
                         ("global_pass", None), ("classical", []), ("colour_weight", 0.0),
                         ("homography_margins", [0.0, 0.0]), ("refine", False)):
        expected = entry.inference.get(key, default)
        assert est.settings[key] == expected, (name, key)
    assert describe_settings(entry.inference) in (ROOT / entry.card).read_text(), \
        f"{entry.card} does not state {name}'s default inference ({describe_settings(entry.inference)})"
    # the caller's options still win
    assert nccflow.load_estimator(name, device="cpu", coarse_to_fine=()).settings["coarse_to_fine"] == []


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_metrics_come_from_the_committed_evidence(name):
    entry = SHIPPED_MODELS[name]
    table = json.loads((ROOT / entry.evidence).read_text())["table"][entry.evidence_row]
    assert entry.metrics and {g: round(table[g]["epe"], 3) for g in entry.metrics} == entry.metrics


def test_default_model_is_shipped():
    assert DEFAULT_MODEL in SHIPPED_MODELS


@pytest.mark.parametrize("name", sorted(SHIPPED_MODELS))
def test_a_shipped_model_gives_its_committed_figure(name, samples):
    """The shipped weights, loaded as users load them (defaults, float32), give the committed FlyingChairs figure
    of their entry: the package's structure and inference path change nothing in the numbers."""
    from paths import SAMPLE_GROUPS

    from nccflow.data import from_spec
    from nccflow.evaluation.evaluate import evaluate

    group = "chairs 00001-00003"
    est = nccflow.load_estimator(name, device="cpu", precision="float32")
    result = evaluate(est, from_spec(SAMPLE_GROUPS[group].format(samples)), progress=False)
    assert result["image"]["epe"] == pytest.approx(SHIPPED_MODELS[name].metrics[group], abs=2e-3)
