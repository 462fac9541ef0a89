"""Dataset spec strings: ``NAME:ROOT[:SPLIT]``, several joined with ``+`` into one training mix.

NAME is one of ``chairs``, ``sintel-clean``, ``sintel-final``, ``sintel`` (both passes), ``kitti2015``,
``kitti2012`` (both ground truths: all pixels from ``flow_occ``, the ``_noc`` figures from ``flow_noc``),
``kitti2015-occ``, ``kitti2015-noc``, ``kitti2012-occ``, ``kitti2012-noc`` (one ground-truth folder alone),
``kitti-multiview``, ``things``, ``frames``, ``video``, ``synthetic``. Examples:
``chairs:/data/FlyingChairs_release:train``, ``sintel-clean:/data/Sintel:training``,
``kitti2015:/data/KITTI2015:training``, ``frames:./my_frames``, ``video:clip.mp4``, and for the built-in
data ``synthetic:LENGTH[:SEED]`` (``synthetic:200:7``; ``synthetic`` alone gives 1000 pairs of seed 0).
``frames:FOLDER:K`` and ``video:FILE:K`` pair frame t with frame t + K (K = 1 by default); their clips are
cleaned (:mod:`nccflow.data.cleaning`) before use. ``teacher:FOLDER`` reads pairs labelled by a classical teacher
(:mod:`nccflow.data.teacher`), and ``warped:LENGTH:SEED:SPEC`` makes LENGTH pairs with exact flow from the first
frames of another spec's pairs (``warped:2000:0:video:clip.mp4``; :mod:`nccflow.data.warped`).
"""

from __future__ import annotations

from torch.utils.data import ConcatDataset, Dataset

from .benchmarks import KITTI2012, KITTI2015, FlyingChairs, FlyingThings3D, KITTIMultiview, Sintel
from .cleaning import CleaningConfig
from .footage import FrameFolder, Video
from .synthetic import SyntheticFlow
from .teacher import TeacherPairs
from .warped import WarpConfig, WarpedFrames

__all__ = ["from_spec", "SPEC_NAMES", "DatasetSpecError"]


class DatasetSpecError(ValueError):
    """A dataset spec string that names no dataset, or arguments a reader refuses; names the spec."""

SPEC_NAMES = ("chairs", "sintel-clean", "sintel-final", "sintel", "kitti2015", "kitti2012", "kitti2015-occ",
              "kitti2015-noc", "kitti2012-occ", "kitti2012-noc", "kitti-multiview", "things", "frames", "video",
              "synthetic", "teacher", "warped")


def _one(spec: str, footage: CleaningConfig | None, warp: WarpConfig | None = None, **synthetic_options) -> Dataset:
    try:
        return _build(spec, footage, warp, **synthetic_options)
    except ValueError as e:
        if type(e) is not ValueError:  # the readers' own errors (layout, format) already name the path
            raise
        raise DatasetSpecError(f"dataset spec {spec!r}: {e}") from e


def _build(spec: str, footage: CleaningConfig | None, warp: WarpConfig | None = None,
           **synthetic_options) -> Dataset:
    name, _, rest = spec.partition(":")
    name = name.strip().lower()
    if name not in SPEC_NAMES:
        raise DatasetSpecError(f"dataset spec {spec!r}: unknown name {name!r}; expected one of "
                               f"{', '.join(SPEC_NAMES)}")
    if name == "synthetic":
        parts = [p for p in rest.split(":") if p] if rest else []
        try:
            length = int(parts[0]) if parts else 1000
            seed = int(parts[1]) if len(parts) > 1 else 0
        except ValueError as e:
            raise DatasetSpecError(f"dataset spec {spec!r}: expected synthetic[:LENGTH[:SEED]] with integers") from e
        return SyntheticFlow(length=length, seed=seed, **synthetic_options)
    if name == "warped":
        length, seed, inner = (rest.split(":", 2) + ["", "", ""])[:3]
        if not (length.isdigit() and seed.isdigit() and inner):
            raise DatasetSpecError(f"dataset spec {spec!r}: expected warped:LENGTH:SEED:SPEC with integers and a "
                                   "dataset spec (warped:2000:0:video:clip.mp4)")
        return WarpedFrames(_one(inner, footage, warp, **synthetic_options), int(length), int(seed), warp)
    if not rest:
        raise DatasetSpecError(f"dataset spec {spec!r}: expected {name}:ROOT[:SPLIT]")
    if name == "teacher":
        return TeacherPairs(rest)
    # The split is the last field only when it is a known word, so Windows-like roots with ':' still parse.
    root, _, split = rest.rpartition(":")
    known = {"train", "val", "validation", "all", "training", "test", "testing", "TRAIN", "TEST"}
    if not root or split not in known and not split.isdigit():
        root, split = rest, ""
    if name == "chairs":
        return FlyingChairs(root, split or "train")
    if name.startswith("sintel"):
        passes = {"sintel-clean": "clean", "sintel-final": "final", "sintel": "both"}[name]
        return Sintel(root, split or "training", passes)
    if name.startswith(("kitti2015", "kitti2012")):
        reader = KITTI2015 if name.startswith("kitti2015") else KITTI2012
        gt = name.partition("-")[2] or "both"
        return reader(root, split or "training", gt)
    if name == "kitti-multiview":
        return KITTIMultiview(root, split or "training")
    if name == "things":
        return FlyingThings3D(root, split or "TRAIN")
    if name == "frames":
        return FrameFolder(root, int(split) if split.isdigit() else 1, cleaning=footage)
    return Video(root, int(split) if split.isdigit() else 1, cleaning=footage)


def from_spec(spec: str, footage: CleaningConfig | None = None, warp: WarpConfig | None = None,
              **synthetic_options) -> Dataset:
    """Build a dataset from a spec string (see the module docstring); ``+`` concatenates several.

    ``footage`` is how ``frames`` and ``video`` parts are cleaned (scene cuts, letterbox bars, static pairs;
    :mod:`nccflow.data.cleaning`); None gives the default :class:`CleaningConfig` (cuts skipped, bars cropped).
    ``warp`` is the motions of ``warped`` parts (:class:`WarpConfig`; None: its defaults).
    ``synthetic_options`` (e.g. ``size=(96, 128)``) are passed to :class:`SyntheticFlow` parts.
    """
    footage = footage if footage is not None else CleaningConfig()
    parts = [p for p in spec.split("+") if p.strip()]
    if not parts:
        raise DatasetSpecError("empty dataset spec")
    datasets = [_one(p.strip(), footage, warp, **synthetic_options) for p in parts]
    return datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)
