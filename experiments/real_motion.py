"""Real motion (issue 20): every candidate model and inference setting on small and large motion, against DIS.

    python experiments/real_motion.py [--part samples|synthetic|warped|strided|speed|all] [--models ...]

Each part writes ``docs/real-motion/PART.json``; ``docs/real-motion.md`` is then rewritten from all of them.

- ``samples``: per-image EPE on the real benchmark pairs of ``../shared/data/samples`` (FlyingChairs, Sintel
  alley_1 clean / final, KITTI 2015 000000) at native resolution.
- ``synthetic``: the ``synthetic-large`` part of :mod:`large_motion` (436x1024, motions up to ~200 px): EPE, also
  per speed band (s0-10, s10-40, s40+).
- ``warped``: ``footage-warped`` (real held-out frames under known homographies, 20-200 px): EPE.
- ``driving``: ``synthetic-driving`` (8 streets at the KITTI size and calibration, the camera driving 0.8-2.8 m
  per frame, cars moving on their own; flow expanding from the horizon, 99th percentile 166 px, at most 333 px:
  ``experiments/large_motion.txt``): EPE, also per speed band.
- ``strided``: ``footage-strided`` (held-out clips at strides 4 and 8, no ground truth): label-free figures;
  compare methods by ``photo`` and ``fb`` (``census`` favours the networks, trained on it).
- ``speed``: seconds per 448x1024 pair (:func:`speed_pair`) of the settings asked for (median of 3 after a warm-up),
  in one run.
- ``adapt``: the first real sample pair of each group adapted on itself (the default :class:`nccflow.inference.adapt.AdaptConfig`, guarded)
  with the shipped default model and its default settings: EPE before / after, whether the guard kept the copy,
  seconds; DIS medium beside it.

The candidates: the shipped models, the run folders of recipes in progress (:data:`RUNS`, when present), each under
the inference settings of :data:`SETTINGS`; OpenCV DIS (fast, medium) and OpenCV-contrib's DenseRLOF as the
classical references.

Attribution (:data:`ABLATIONS`): the shipped default with one part taken out at a time — the network replaced by one
that predicts zero flow (:class:`ZeroFlowNetwork`; the starts then give zero and the pair's dominant translation),
the homography candidate, both classical candidates, the refinement, the global start, the coarse pass — and the
network alone (one pass at a longer side of 384 or 512 px, nothing classical). ``--ablations`` runs those rows for
every model named, beside the baselines.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from large_motion import SyntheticDriving, WarpedFootage, footage_strided, synthetic_large  # noqa: E402
from model_card import OpenCVFlow  # noqa: E402
from paths import ROOT, SAMPLE_GROUPS, SAMPLES  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.core.precision import network_input  # noqa: E402
from nccflow.core.warping import backward_warp, in_frame_mask, resize_flow  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator  # noqa: E402
from nccflow.inference.choice import fuse_flows  # noqa: E402
from nccflow.inference.classical import dis_flow  # noqa: E402
from nccflow.inference.refinement import refine_flow  # noqa: E402
from nccflow.losses.occlusion import brox_visibility  # noqa: E402
from nccflow.models.base import FlowNetwork  # noqa: E402
from nccflow.models.fitting import fit_to_network  # noqa: E402
from nccflow.training.trainer import find_latest_checkpoint  # noqa: E402

OUT = ROOT / "docs" / "real-motion"
TABLES = ROOT / "docs" / "real-motion.md"
GROUND_TRUTH_PARTS = ("samples", "synthetic", "warped", "driving")
PARTS = ("samples", "synthetic", "warped", "driving", "strided", "speed", "adapt")
# footage-cpu's default inference before 0.4.0 (nccflow.inference.shipped), the base of the variants.
_DEFAULT = {"max_side": 384, "coarse_to_fine": (192,), "starts": ("zero", "global"), "refine": True}
# Inference settings compared (Estimator keyword arguments); "native" is one pass at the input size.
SETTINGS = {
    "native": {},
    "c2f 192-384": {"coarse_to_fine": (192, 384)},
    "c2f 256-512": {"coarse_to_fine": (256, 512)},
    "c2f 384 + fuse": {"coarse_to_fine": (384,), "fuse": True},
    "c2f 192-384 + fuse": {"coarse_to_fine": (192, 384), "fuse": True},
    "c2f 256-512 + fuse": {"coarse_to_fine": (256, 512), "fuse": True},
    "c2f 192-384 + fuse + global": {"coarse_to_fine": (192, 384), "fuse": True, "starts": ("global",)},
    "c2f 256-512 + fuse + global": {"coarse_to_fine": (256, 512), "fuse": True, "starts": ("global",)},
    "global + fuse": {"fuse": True, "starts": ("global",)},
    # "two starts": chains from zero and from the dominant translation through every pass, chosen per pixel after the
    # last one (judged at its working size).
    "c2f 192-384 + two starts": {"coarse_to_fine": (192, 384), "starts": ("zero", "global")},
    "c2f 192-384 + two starts + fuse": {"coarse_to_fine": (192, 384), "starts": ("zero", "global"), "fuse": True},
    "c2f 256-512 + two starts": {"coarse_to_fine": (256, 512), "starts": ("zero", "global")},
    "c2f 384 + two starts": {"coarse_to_fine": (384,), "starts": ("zero", "global")},
    # "refine": variational refinement at the input size after the network (nccflow.inference.refinement).
    # "192-384": a chain at 192 px, then the final pass at a longer side of 384 (max_side), the input size refined.
    "native + refine": {"refine": True},
    "192-384 two starts": {"max_side": 384, "coarse_to_fine": (192,), "starts": ("zero", "global")},
    "192-384 two starts + refine": {"max_side": 384, "coarse_to_fine": (192,), "starts": ("zero", "global"),
                                    "refine": True},
    "192-384 two starts + fuse + refine": {"max_side": 384, "coarse_to_fine": (192,), "starts": ("zero", "global"),
                                           "fuse": True, "refine": True},
    "256-512 two starts + refine": {"max_side": 512, "coarse_to_fine": (256,), "starts": ("zero", "global"),
                                    "refine": True},
    "c2f 192-384 + two starts + refine": {"coarse_to_fine": (192, 384), "starts": ("zero", "global"), "refine": True},
    "c2f 192-384 + fuse + global + refine": {"coarse_to_fine": (192, 384), "fuse": True, "starts": ("global",),
                                             "refine": True},
    # The default with other refinement parameters (the fields of VariationalConfig that differ from VARIATIONAL):
    # no pyramid; 3 levels an octave apart (1/4, 1/2, 1) instead of 5 at 1/sqrt(2); half the fixed-point
    # iterations; the gradient-constancy weight doubled.
    "192-384 two starts + refine at the input size only": {**_DEFAULT, "refinement": {"levels": 1}},
    "192-384 two starts + refine, 3 octave levels": {**_DEFAULT, "refinement": {"levels": 3, "ratio": 0.5}},
    "192-384 two starts + refine, 5 fixed-point iterations": {**_DEFAULT, "refinement": {"fixed_point_iterations": 5}},
    "192-384 two starts + refine, gamma 20": {**_DEFAULT, "refinement": {"gamma": 20.0}},
    # "global from 96": the global start's chain begins with a pass at 96 px; "+ DIS": OpenCV DIS medium at the
    # input size is a third candidate of the per-pixel choice ("+ DIS" was footage-cpu's default in 0.4.0).
    "192-384 two starts + refine, global from 96": {**_DEFAULT, "global_pass": 96},
    "192-384 two starts + refine, + DIS": {**_DEFAULT, "classical": ("dis",)},
    "192-384 two starts + refine, global from 96 + DIS": {**_DEFAULT, "global_pass": 96, "classical": ("dis",)},
    # "colour L": the per-pixel choices judge census plus L times the colour difference (Estimator colour_weight;
    # "+ DIS, colour 0.03" was footage-cpu's default in 0.5.0).
    **{f"192-384 two starts + refine, + DIS, colour {w}": {**_DEFAULT, "classical": ("dis",), "colour_weight": w}
       for w in (0.03, 0.05, 0.07, 0.1)},
    # "+ homography": the dominant homography of DIS's flow is a fourth candidate (Estimator classical "homography";
    # "+ DIS + homography, colour 0.03" is footage-cpu's default since 0.6.0).
    **{f"192-384 two starts + refine, + DIS + homography, colour {w}": {**_DEFAULT, "classical": ("dis", "homography"),
                                                                         "colour_weight": w}
       for w in (0.03, 0.05)},
    # "margins D / N": on the pairs it dominates, the homography is kept at a pixel unless DIS costs less than (1 - D)
    # x its cost or a chain less than (1 - N) x (Estimator homography_margins, chosen in
    # experiments/homography_margins.txt; footage-cpu's default since 0.7.0).
    "192-384 two starts + refine, + DIS + homography, colour 0.03, margins 0.4 / 0.15": {
        **_DEFAULT, "classical": ("dis", "homography"), "colour_weight": 0.03, "homography_margins": (0.4, 0.15)},
}
DEFAULT_LABEL = "192-384 two starts + refine, + DIS + homography, colour 0.03, margins 0.4 / 0.15"  # footage-cpu's
# cheaper refinements of the default: a pyramid of 3 octaves (1.31 the input's pixels against 1.94) or half the
# fixed-point iterations
SETTINGS[f"{DEFAULT_LABEL}, refined on 3 octave levels"] = {**SETTINGS[DEFAULT_LABEL],
                                                            "refinement": {"levels": 3, "ratio": 0.5}}
SETTINGS[f"{DEFAULT_LABEL}, refined with 5 fixed-point iterations"] = {**SETTINGS[DEFAULT_LABEL],
                                                                       "refinement": {"fixed_point_iterations": 5}}


# The shipped default with one part taken out at a time, and the network alone: label -> Estimator options. The
# network-replaced row is ABLATION_ZERO, run by the same options on ZeroFlowNetwork.
_SHIPPED = SETTINGS[DEFAULT_LABEL]
ABLATION_ZERO = f"{DEFAULT_LABEL}, network replaced by zero flow"
# The default again in the ablations' own run (one thread), so that each row it is compared with comes from the same
# run; the DEFAULT_LABEL row stays the 2-thread run that the shipped metrics cite.
DEFAULT_IN_ABLATIONS = f"{DEFAULT_LABEL}, in the ablations' run"
ABLATIONS = {
    DEFAULT_LABEL: _SHIPPED,
    DEFAULT_IN_ABLATIONS: _SHIPPED,
    ABLATION_ZERO: _SHIPPED,
    f"{DEFAULT_LABEL}, without the homography candidate": {**_SHIPPED, "classical": ("dis",),
                                                            "homography_margins": (0.0, 0.0)},
    f"{DEFAULT_LABEL}, without the classical candidates": {**_SHIPPED, "classical": (),
                                                            "homography_margins": (0.0, 0.0)},
    f"{DEFAULT_LABEL}, without the refinement": {**_SHIPPED, "refine": False},
    f"{DEFAULT_LABEL}, without the global start": {**_SHIPPED, "starts": ("zero",)},
    f"{DEFAULT_LABEL}, without the coarse pass": {**_SHIPPED, "coarse_to_fine": ()},
    "network alone, one pass at 384": {"max_side": 384},
    "network alone, one pass at 512": {"max_side": 512},
}
for _label, _options in ABLATIONS.items():
    SETTINGS.setdefault(_label, _options)


class ZeroFlowNetwork(FlowNetwork):
    """A network that predicts zero flow for every pair (at 1/4 of its input, as PWCFlow's finest level): the
    "network replaced by zero flow" ablation, run through the same inference as the trained network."""

    def __init__(self, multiple: int = 64) -> None:
        super().__init__(multiple)

    def forward(self, image1, image2, **_):
        b, _, h, w = image1.shape
        return [image1.new_zeros(b, 2, h // 4, w // 4)]


class ChosenAtInputSize(Estimator):
    """The starts' chains compared at the input size instead of the final pass's working size (the evidence for
    :meth:`nccflow.inference.estimator.Estimator._choice_size`)."""

    def _choice_size(self, fit, h):
        return None


class ChosenBeforeTheLastPass(Estimator):
    """The two starts' chains compared after the coarse passes, then one last pass from the winner (the ordering of
    the estimator at 43f5bd2; since then the chains run through every pass before the choice)."""

    def _flow(self, x1, x2):
        h, w = x1.shape[-2:]
        *coarse, final = self.passes(h, w)
        chains = [self._chain(x1, x2, start, coarse) for start in self.starts]
        flow = self._pass(x1, x2, final, fuse_flows(x1, x2, chains, size=self._choice_size(coarse[-1], h)))
        return refine_flow(x1, x2, flow, self.refinement) if self.refine else flow


class GlobalAlsoFromACoarserPass(Estimator):
    """The default, but the global start's chain also runs from a pass at a longer side of 96 px before the coarse
    pass; the two routes are chosen per pixel at the coarse pass's working size, then the final pass runs from the
    winner (the zero start's chain as in the default)."""

    def _flow(self, x1, x2):
        h, w = x1.shape[-2:]
        *coarse, final = self.passes(h, w)
        zero = self._chain(x1, x2, "zero", [*coarse, final])
        coarser = fit_to_network(h, w, self.multiple, max_side=96, mode=self.mode)
        routes = [self._chain(x1, x2, "global", coarse), self._chain(x1, x2, "global", [coarser, *coarse])]
        pan = self._pass(x1, x2, final, fuse_flows(x1, x2, routes, size=coarse[-1].working_size))
        flow = fuse_flows(x1, x2, [zero, pan], size=self._choice_size(final, h))
        return refine_flow(x1, x2, flow, self.refinement) if self.refine else flow


class ThirdChainFromACoarserPass(Estimator):
    """The default with a third chain: from the global start through a pass at a longer side of 96 px, then the
    default's passes; the three chains are chosen per pixel at the final pass's working size."""

    def _flow(self, x1, x2):
        h, w = x1.shape[-2:]
        passes = self.passes(h, w)
        coarser = fit_to_network(h, w, self.multiple, max_side=96, mode=self.mode)
        chains = [self._chain(x1, x2, "zero", passes), self._chain(x1, x2, "global", passes),
                  self._chain(x1, x2, "global", [coarser, *passes])]
        flow = fuse_flows(x1, x2, chains, size=self._choice_size(passes[-1], h))
        return refine_flow(x1, x2, flow, self.refinement) if self.refine else flow


class WithDISFast(Estimator):
    """The default, with DIS's fast preset as the classical candidate instead of its medium one."""

    def _flow(self, x1, x2):
        h, w = x1.shape[-2:]
        passes = self.passes(h, w)
        chains = [self._chain(x1, x2, start, passes) for start in self.starts]
        chains.append(_dis(x1, x2, cv2.DISOPTICAL_FLOW_PRESET_FAST))
        flow = fuse_flows(x1, x2, chains, size=self._choice_size(passes[-1], h))
        return refine_flow(x1, x2, flow, self.refinement)


class WithConsistentDIS(Estimator):
    """The default, but DIS's candidate only where DIS passes its own forward-backward check
    (:func:`nccflow.losses.occlusion.brox_visibility`, DIS run both ways; elsewhere the zero start's chain stands
    in for it); with ``keep_leaving``, also where DIS's flow leaves the frame (no backward flow can confirm it)."""

    keep_leaving = False

    def _flow(self, x1, x2):
        h, w = x1.shape[-2:]
        passes = self.passes(h, w)
        chains = [self._chain(x1, x2, start, passes) for start in self.starts]
        forward, backward = dis_flow(x1, x2), dis_flow(x2, x1)
        consistent = brox_visibility(forward, backward)
        if self.keep_leaving:
            consistent = torch.maximum(consistent, 1 - in_frame_mask(forward))
        chains.append(torch.where(consistent > 0, forward, chains[0]))
        flow = fuse_flows(x1, x2, chains, size=self._choice_size(passes[-1], h))
        return refine_flow(x1, x2, flow, self.refinement)


class WithConsistentOrLeavingDIS(WithConsistentDIS):
    """As "+ DIS where consistent", and also where DIS's flow leaves the frame (no backward flow can confirm it)."""

    keep_leaving = True


class WarpedAtThePassSize(Estimator):
    """The default, but each pass warps the second image at its working size (the image resized to it as the pass
    fits it, then warped by the flow resized to it) instead of at the input size before the fitting: a seventh of
    the pixels of a 448x1024 pair warped in the 384 px pass."""

    def _passes(self, x1, x2, fit, flows):
        n, net = x1.shape[0], self.network
        (h, w), (ph, pw) = fit.working_size, fit.network_size
        small = x2 if (h, w) == fit.input_size else \
            torch.nn.functional.interpolate(x2, size=(h, w), mode="bilinear", align_corners=False)
        targets = [small if f is None else backward_warp(small, resize_flow(f, (h, w))) for f in flows]
        second = torch.nn.functional.pad(torch.cat(targets), (0, pw - w, 0, ph - h), mode="replicate")
        first = network_input(fit.images(x1), net)
        out = net(first.repeat(len(flows), 1, 1, 1), network_input(second, net))[0].float()
        residuals = fit.flow(out).split(n)
        return [r if f is None else r + backward_warp(f, r) for r, f in zip(residuals, flows)]


def _dis(x1, x2, preset):
    """DIS with ``preset`` as :func:`nccflow.inference.classical.dis_flow` runs its medium one."""
    from nccflow.inference.classical import _grey_u8

    dis = cv2.DISOpticalFlow_create(preset)
    return torch.stack([torch.from_numpy(dis.calc(_grey_u8(a), _grey_u8(b), None)).permute(2, 0, 1)
                        for a, b in zip(x1, x2)])


# Settings that need another estimator class: label -> (class, keyword arguments).
VARIANTS = {"192-384 two starts + refine, chosen at the input size": (ChosenAtInputSize, _DEFAULT),
            "192-384 two starts + refine, chosen before the last pass": (ChosenBeforeTheLastPass, _DEFAULT),
            "192-384 two starts + refine, global start also from 96": (GlobalAlsoFromACoarserPass, _DEFAULT),
            "192-384 two starts + refine, third chain from 96": (ThirdChainFromACoarserPass, _DEFAULT),
            "192-384 two starts + refine, + DIS fast": (WithDISFast, _DEFAULT),
            "192-384 two starts + refine, + DIS where consistent": (WithConsistentDIS, _DEFAULT),
            "192-384 two starts + refine, + DIS where consistent or leaving": (WithConsistentOrLeavingDIS, _DEFAULT),
            f"{DEFAULT_LABEL}, warped at the pass's size": (WarpedAtThePassSize, SETTINGS[DEFAULT_LABEL])}
ADAPT_PAIRS_PER_GROUP = 1  # the first pair of each group (an adaptation takes minutes on the 2-core CPU)
RUNS = {"footage-motion-cpu (run)": ROOT / "runs" / "footage-motion-cpu",
        "footage-distill-cpu (run)": ROOT / "experiments" / "campaign" / "footage-distill",
        "footage-distill-w1 (run)": ROOT / "experiments" / "campaign" / "footage-distill-w1",
        "footage-distill-w1-slow (run)": ROOT / "experiments" / "campaign" / "footage-distill-w1-slow"}


def candidates(models: list[str], settings: list[str] | None = None, baselines: bool = True) -> dict:
    """{name: estimator-like}: every model under every setting of ``settings`` (labels of :data:`SETTINGS`, all
    by default; float32, the reference), synthetic-cpu at its old default, then DIS."""
    found, sources = {}, {}
    for name in models:  # a shipped model's name, a checkpoint file, or a run of RUNS (its latest checkpoint)
        run = RUNS.get(name)
        latest = find_latest_checkpoint(run) if run is not None and run.is_dir() else None
        if run is not None and latest is None:
            raise SystemExit(f"--models {name!r}: no checkpoint in {run}")
        sources[name] = latest if run is not None else name
    for name, source in sources.items():
        base = load_estimator(source, device="cpu", precision="float32")
        every = {label: (Estimator, options) for label, options in SETTINGS.items()} | VARIANTS
        for label, (cls, options) in every.items():
            if settings and label not in settings:
                continue
            model = ZeroFlowNetwork(base.model.multiple) if label == ABLATION_ZERO else base.model
            found[f"{name} | {label}"] = cls(model, device="cpu", precision="float32", **options)
    if baselines:
        found["synthetic-cpu | max_side 256 (its old default)"] = load_estimator("synthetic-cpu", device="cpu",
                                                                               precision="float32", max_side=256)
        found["DIS medium"] = OpenCVFlow("dis-medium")
        found["DIS fast"] = OpenCVFlow("dis-fast")
        found["DenseRLOF (OpenCV-contrib, default parameters)"] = OpenCVFlow("dense-rlof")
        found["zero flow"] = zero_flow_estimator()  # the floor: a method that finds no motion scores this
    return found


def _row(result: dict) -> dict:
    if "label_free" in result:
        return {**result["label_free"], "pairs": result["count"]}
    image = result["image"]
    return {k: image[k] for k in ("epe", "epe_geomean", "flall", "s0-10", "s10-40", "s40+") if k in image} | {"pairs": result["count"]}


def _evaluate_all(methods: dict, datasets: dict) -> dict:
    table = {}
    for name, method in methods.items():
        t0 = time.perf_counter()
        table[name] = {g: _row(evaluate(method, ds, progress=False)) for g, ds in datasets.items()}
        brief = {g: round(v.get("epe", v.get("photo", float("nan"))), 3) for g, v in table[name].items()}
        print(f"{name}: {brief} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return table


def part_samples(methods: dict) -> dict:
    return _evaluate_all(methods, {g: from_spec(s.format(SAMPLES)) for g, s in SAMPLE_GROUPS.items()})


def part_synthetic(methods: dict) -> dict:
    return _evaluate_all(methods, {"synthetic-large (8 pairs, 436x1024)": synthetic_large(8)})


def part_warped(methods: dict) -> dict:
    return _evaluate_all(methods, {"footage-warped (12 pairs, 6 clips)": WarpedFootage(per_clip=2)})


def part_driving(methods: dict) -> dict:
    return _evaluate_all(methods, {"synthetic-driving (8 pairs, 375x1242)": SyntheticDriving(8)})


def part_strided(methods: dict) -> dict:
    return _evaluate_all(methods, footage_strided(pairs_per_clip=1))


def speed_pair() -> tuple[torch.Tensor, torch.Tensor]:
    """The pair every setting is timed on: Sintel alley_1 (clean) resized to 448x1024, real content (DIS's time
    depends on it; the network's does not)."""
    images = from_spec(SAMPLE_GROUPS["sintel clean alley_1"].format(SAMPLES))[0]["images"]
    pair = torch.nn.functional.interpolate(images, size=(448, 1024), mode="bilinear", align_corners=False).clamp(0, 1)
    return pair[0:1], pair[1:2]


def part_speed(methods: dict) -> dict:
    x1, x2 = speed_pair()
    nets = {k: m for k, m in methods.items() if isinstance(m, Estimator)}  # classical methods and zero flow: not timed
    times = {k: [] for k in nets}
    for m in nets.values():
        m.predict_batch(x1, x2)  # warm-up
    for _ in range(3):  # alternate the settings within each round: the machine's speed drifts
        for k, m in nets.items():
            t0 = time.perf_counter()
            m.predict_batch(x1, x2)
            times[k].append(time.perf_counter() - t0)
    return {k: {"seconds": statistics.median(v), "all": v} for k, v in times.items()}


def part_adapt(methods: dict) -> dict:
    from torch.utils.data import Subset

    est = load_estimator("footage-cpu", device="cpu", precision="float32")
    dis = OpenCVFlow("dis-medium")
    table = {"settings": est.settings}
    for g, spec in SAMPLE_GROUPS.items():
        ds = from_spec(spec.format(SAMPLES))
        rows = []
        for i in range(min(len(ds), ADAPT_PAIRS_PER_GROUP)):
            pair = Subset(ds, [i])
            t0 = time.perf_counter()
            adapted = est.adapt(pair, progress=False)
            seconds = time.perf_counter() - t0
            rows.append({"before": evaluate(est, pair, progress=False)["image"]["epe"],
                         "after": evaluate(adapted, pair, progress=False)["image"]["epe"],
                         "dis medium": evaluate(dis, pair, progress=False)["image"]["epe"],
                         "kept": adapted.adapted["kept"], "seconds": seconds,
                         "held_out_census": [adapted.adapted["before"]["census"], adapted.adapted["after"]["census"]]})
            print(g, i, rows[-1], flush=True)
        table[g] = {k: float(np.mean([r[k] for r in rows])) for k in ("before", "after", "dis medium", "seconds")}
        table[g]["kept"] = sum(r["kept"] for r in rows)
        table[g]["pairs"] = rows
    return table


def machine() -> str:
    return (f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch {torch.__version__}, "
            f"python {platform.python_version()}")


def _cell(name: str) -> str:
    """A method's name as a Markdown table cell (the JSON keys are "MODEL | SETTING")."""
    return name.replace(" | ", ", ")


def _overview() -> list[str]:
    """Every method of the samples part with its EPE on each group of the ground-truth parts
    (:data:`GROUND_TRUTH_PARTS`) side by side ("-" where a part did not measure it), their mean (each group counts
    once; only for the methods measured on all), and its seconds per pair where the speed part has it."""
    parts = [json.loads((OUT / f"{p}.json").read_text())["table"] for p in GROUND_TRUTH_PARTS
             if (OUT / f"{p}.json").is_file()]
    if len(parts) < len(GROUND_TRUTH_PARTS):
        return []
    speed = json.loads((OUT / "speed.json").read_text())["table"] if (OUT / "speed.json").is_file() else {}
    groups = [(i, g) for i, t in enumerate(parts) for g in next(iter(t.values()))]
    lines = ["## overview", "", f"EPE of every method on the {len(parts)} parts with ground truth; `mean` counts each "
             "group once (only for the methods measured on all); seconds from the speed part (one run, when it timed "
             "the method).", "",
             f"| method | {' | '.join(g for _, g in groups)} | mean | s per 448x1024 pair |",
             "|---|" + "---|" * (len(groups) + 2)]
    for name in parts[0]:
        values = [parts[i][name][g]["epe"] if name in parts[i] else None for i, g in groups]
        cells = ["-" if v is None else f"{v:.3f}" for v in values]
        mean = "-" if None in values else f"{np.mean(values):.3f}"
        seconds = f"{speed[name]['seconds']:.3f}" if name in speed else "-"
        lines.append(f"| {_cell(name)} | {' | '.join(cells)} | {mean} | {seconds} |")
    measured = [name for name in parts[0]
                if all(name in parts[i] and "epe_geomean" in parts[i][name][g] for i, g in groups)]
    if measured:
        lines += ["", "Per-pair geometric mean of the EPE (px; `nccflow.evaluation.evaluate.geometric_mean_epe`: every "
                  "pair weighs the same in ratio) of the methods measured since it was recorded; `mean` is the mean of "
                  "the groups' geometric means.", "", f"| method | {' | '.join(g for _, g in groups)} | mean |",
                  "|---|" + "---|" * (len(groups) + 1)]
        for name in measured:
            values = [parts[i][name][g]["epe_geomean"] for i, g in groups]
            lines.append(f"| {_cell(name)} | {' | '.join(f'{v:.3f}' for v in values)} | {np.mean(values):.3f} |")
    return lines + [""]


def write_tables() -> None:
    lines = ["# Real motion: models and inference settings on small and large motion", "",
             "Written by `experiments/real_motion.py` from `docs/real-motion/*.json` (per-image mean EPE in px; "
             "label-free figures where there is no ground truth). Lower is better everywhere.", ""]
    lines += _overview()
    lines += ["## settings", "", "A row named MODEL, SETTING ran MODEL with these `Estimator` keyword arguments (float32; "
              "the options not named are the estimator's defaults: one pass at the input size from zero, no "
              "refinement).",
              "", "| setting | Estimator arguments |", "|---|---|"]
    lines += [f"| {label} | `{options}` |" for label, options in SETTINGS.items()]
    lines += [f"| {label} | `{options}`; {' '.join(cls.__doc__.split())} |" for label, (cls, options) in VARIANTS.items()]
    lines.append("")
    for part in PARTS:
        path = OUT / f"{part}.json"
        if not path.is_file():
            continue
        data = json.loads(path.read_text())
        runs = data.get("runs") or [{"machine": data["machine"], "date": data["date"]}]
        lines += [f"## {part}", ""] + [f"Machine: {r['machine']}; {r['date']}" + (
            f" ({len(r['methods'])} rows)." if len(runs) > 1 and "methods" in r else ".") for r in runs] + [""]
        table = data["table"]
        if part == "adapt":
            lines += [f"Settings: `{table['settings']}`.", "", "| group | before | after | DIS medium | kept | s per pair |",
                      "|---|---|---|---|---|---|"]
            lines += [f"| {g} | {r['before']:.3f} | {r['after']:.3f} | {r['dis medium']:.3f} | {r['kept']} of "
                      f"{len(r['pairs'])} | {r['seconds']:.0f} |" for g, r in table.items() if g != "settings"]
        elif part == "speed":
            lines += ["| method | s per 448x1024 pair |", "|---|---|"]
            lines += [f"| {_cell(k)} | {v['seconds']:.3f} |" for k, v in table.items()]
        else:
            groups = list(next(iter(table.values())))
            key = "photo" if part == "strided" else "epe"
            lines += [f"| method | {' | '.join(groups)} | mean |", "|---|" + "---|" * (len(groups) + 1)]
            for name, row in table.items():
                values = [row[g][key] for g in groups]
                lines.append(f"| {_cell(name)} | {' | '.join(f'{v:.3f}' for v in values)} | {np.mean(values):.3f} |")
            if part == "strided":
                lines += ["", "Figures: `photo` (mean |grey difference| 0-255 after warping, over visible pixels). "
                              "The JSON also holds census, fb and occluded; their means over the clips:", "",
                          "| method | photo | fb | census | occluded |", "|---|---|---|---|---|"]
                lines += [f"| {_cell(name)} | " + " | ".join(f"{np.mean([r[k] for r in row.values()]):.3f}"
                                                              for k in ("photo", "fb", "census", "occluded")) + " |"
                          for name, row in table.items()]
        lines.append("")
    tmp = TABLES.with_name(f".{TABLES.name}.{os.getpid()}.tmp")
    tmp.write_text("\n".join(lines))
    tmp.replace(TABLES)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", default="all", choices=(*PARTS, "all", "tables"))
    parser.add_argument("--models", nargs="+", default=["footage-cpu"],
                        help=f"shipped models, checkpoint files or runs ({', '.join(map(repr, RUNS))})")
    parser.add_argument("--settings", nargs="+", default=None,
                        help="labels of SETTINGS and VARIANTS to run (default: all)")
    parser.add_argument("--ablations", action="store_true",
                        help="run the ABLATIONS rows (with --settings, those and the ones named)")
    parser.add_argument("--no-baselines", dest="baselines", action="store_false",
                        help="skip synthetic-cpu and DIS (their rows stay from the earlier run)")
    args = parser.parse_args()
    OUT.mkdir(parents=True, exist_ok=True)
    if args.part != "tables":
        # the default's own row stays the one its shipped metrics cite (docs/real-motion/samples.json, 2 threads)
        ablations = [k for k in ABLATIONS if k != DEFAULT_LABEL]
        settings = [*(args.settings or []), *ablations] if args.ablations else args.settings
        methods = candidates(args.models, settings, args.baselines) if args.part != "adapt" else {}
        for part in PARTS if args.part == "all" else (args.part,):
            table = globals()[f"part_{part}"](methods)
            path = OUT / f"{part}.json"
            run = {"machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "methods": list(table)}
            record = {"machine": run["machine"], "date": run["date"], "table": table, "runs": [run]}
            # A later run adds its rows (and replaces those it measured again); times are compared within one run only.
            if path.is_file() and part not in ("adapt", "speed"):
                old = json.loads(path.read_text())
                runs = old.get("runs") or [{"machine": old["machine"], "date": old["date"],
                                            "methods": list(old["table"])}]
                record = {**record, "table": {**old["table"], **table}, "runs": [*runs, run]}
            tmp = OUT / f".{part}.json.{os.getpid()}.tmp"
            tmp.write_text(json.dumps(record, indent=1))
            tmp.replace(path)
    write_tables()
    print(f"wrote {TABLES}")


if __name__ == "__main__":
    main()
