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
        inference: :class:`nccflow.Estimator` settings it runs with by default, chosen on the evidence in
            ``evidence`` (repository path of the committed output).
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


def describe_settings(settings: dict) -> str:
    """The inference settings in words, as the model cards state them."""
    starts = settings.get("starts") or ["zero"]
    starts = [starts] if isinstance(starts, str) else list(starts)
    coarse = settings.get("coarse_to_fine") or []
    final = f"a longer side of at most {settings['max_side']} px" if settings.get("max_side") else "the input size"
    chain = (f"coarse-to-fine passes at {', '.join(str(s) for s in coarse)} px, then at {final}" if coarse
             else f"one pass at {final}")
    classical = settings.get("classical") or []
    classical = [classical] if isinstance(classical, str) else list(classical)
    names = {"dis": "OpenCV's DIS flow at the input size",
             "homography": "the dominant homography of DIS's flow (RANSAC)"}
    if starts == ["zero", "global"]:
        chain += ", from zero and from the pair's dominant translation (phase correlation)"
    elif starts == ["global"]:
        chain += ", started from the pair's dominant translation (phase correlation)"
    first = coarse[0] if coarse else settings.get("max_side")  # the first pass's longer side, where it is known
    if settings.get("global_pass") and "global" in starts and (first is None or settings["global_pass"] < first):
        chain += f", the translation's chain from a first pass at {settings['global_pass']} px"
    judge = "local census error"
    if settings.get("colour_weight"):
        judge += f" plus {float(settings['colour_weight']):g} x the colour difference"
    if classical:
        chosen = ["the two chains" if len(starts) == 2 else "the chain", *(names.get(c, c) for c in classical)]
        chain += f"; {', '.join(chosen[:-1])} and {chosen[-1]} chosen per pixel by {judge}"
        margins = settings.get("homography_margins") or (0, 0)
        if "homography" in classical and any(margins):
            chain += (f", the homography kept at a pixel unless DIS's cost there is below {1 - float(margins[0]):g} "
                      f"times its own or a chain's below {1 - float(margins[1]):g} times")
    elif len(starts) == 2:
        chain += f", the two chosen per pixel by {judge}"
    parts = [chain]
    if settings.get("fuse") and (coarse or starts != ["zero"]):
        parts.append(f"fused per pixel with a single pass by {judge}")
    if settings.get("refine"):
        from .refinement import as_variational_config  # not at import: the command line's --help stays torch-free

        levels = as_variational_config(settings.get("refinement")).levels
        parts.append(f"refined at the input resolution by variational refinement (a {levels}-level pyramid, OpenCV)")
    return "; ".join(parts)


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
