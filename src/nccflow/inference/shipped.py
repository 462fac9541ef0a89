"""The models that ship with the package, each an entry that describes itself (as torchvision's weights enums do):
its file, how it was trained and on what, at which size, the inference settings it is meant to run with, its
parameter count and the errors measured with those settings.

:func:`nccflow.load_estimator` runs a shipped model with its entry's ``inference`` settings (the caller's options
win); the command line lists the entries in its help; ``tests/test_shipped.py`` checks every entry against its
file (parameter count, training size) and against the committed outputs its metrics come from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from .settings import describe_settings

__all__ = ["ShippedModel", "SHIPPED_MODELS", "DEFAULT_MODEL", "describe_settings"]

_WEIGHTS = Path(__file__).parents[1] / "weights"


@dataclass(frozen=True)
class ShippedModel:
    """One shipped model.

    Attributes:
        name: what ``--checkpoint`` and :func:`nccflow.load_estimator` take.
        file: the checkpoint in the package.
        summary: one line on what it is.
        recipe: the committed script that trained it (repository path).
        data: what it trained on; licence: the terms of that data.
        train_size: (H, W) of its training crops.
        inference: :class:`nccflow.Estimator` settings it runs with by default (keyword options of
            :class:`~nccflow.inference.settings.InferenceSettings`; :func:`describe_settings` says them in the
            card's words), chosen on the evidence in ``evidence`` (repository path of the committed output).
        parameters: number of network parameters.
        metrics: per-image mean EPE (px) on the real samples with ``inference`` (float32): the row
            ``evidence_row`` of the committed output ``evidence``.
        card: the model card (repository path).
    """

    name: str
    file: Path
    summary: str
    recipe: str
    data: str
    licence: str
    train_size: tuple[int, int]
    inference: dict = field(default_factory=dict)
    parameters: int = 0
    metrics: dict = field(default_factory=dict)
    evidence: str = ""
    evidence_row: str = ""
    card: str = ""


DEFAULT_MODEL = "footage-cpu"

SHIPPED_MODELS: dict[str, ShippedModel] = {
    "footage-cpu": ShippedModel(
        name="footage-cpu", file=_WEIGHTS / "footage-cpu.pt",
        summary="small PWC-Net fine-tuned from synthetic-cpu on real footage without ground truth (the default)",
        recipe="experiments/train_footage_model.py",
        data="5 clips of ../shared/data/footage/permissive (strides 1 and 2-3) + 2000 built-in synthetic pairs",
        licence="footage MIT / Apache-2.0 / CC BY 3.0; synthetic textures from scikit-image's bundled photographs",
        train_size=(256, 384),
        inference={"max_side": 384, "coarse_to_fine": [192], "starts": ["zero", "global"],
                   "classical": ["dis", "homography"], "colour_weight": 0.03, "homography_margins": [0.4, 0.15],
                   "refine": True},
        parameters=679_334,
        metrics={"chairs 00001-00003": 2.828, "sintel clean alley_1": 0.249, "sintel final alley_1": 0.256,
                 "kitti 2015 000000": 24.773},
        evidence="docs/real-motion/samples.json",
        evidence_row="footage-cpu | 192-384 two starts + refine, + DIS + homography, colour 0.03, margins 0.4 / 0.15",
        card="docs/model_card_footage.md"),
    "synthetic-cpu": ShippedModel(
        name="synthetic-cpu", file=_WEIGHTS / "synthetic-cpu.pt",
        summary="small PWC-Net trained on the built-in synthetic data only (footage-cpu's starting point)",
        recipe="experiments/train_shipped_model.py", data="4000 built-in synthetic pairs at 96x128",
        licence="synthetic textures from scikit-image's bundled photographs",
        train_size=(96, 128), inference={"max_side": 256}, parameters=679_334,
        metrics={"chairs 00001-00003": 4.054, "sintel clean alley_1": 1.566, "sintel final alley_1": 1.458,
                 "kitti 2015 000000": 40.652},
        evidence="docs/real-motion/samples.json", evidence_row="synthetic-cpu | max_side 256 (its old default)",
        card="docs/model_card.md"),
}
