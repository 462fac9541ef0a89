"""The inference settings as named stages (nccflow.inference.settings): a candidate added in one file reaches the
estimator, the command line, the corpus digest and the words of the model cards; every command that infers has
the same inference flags; the options round-trip through the stages; a shipped model's plain network pass runs
from the command line."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow
from nccflow.cli.main import build_parser, main
from nccflow.core.io import read_flow, write_image
from nccflow.inference.candidates import CANDIDATES, Candidate, register_candidate
from nccflow.inference.settings import OPTIONS, InferenceSettings, describe_settings
from nccflow.models import FlowNetwork

SHIFT = 3.0


class StillNetwork(FlowNetwork):
    """Answers zero flow everywhere: wrong for a pair that moves."""

    def __init__(self) -> None:
        super().__init__(multiple=32)
        self.register_buffer("zero", torch.zeros(()))

    def forward(self, image1, image2):
        b, _, h, w = image1.shape
        return [self.zero.expand(b, 2, h // 4, w // 4).clone()]


# ---- a newcomer's candidate: this class and its registration are all it takes
class KnownShift(Candidate):
    """A candidate that knows the motion: SHIFT px to the right, on the first pair of a batch only."""

    name = "known-shift"
    words = f"a shift of {SHIFT:g} px to the right"
    called = "the shift"

    def flow(self, image1, image2, earlier):
        flow = torch.zeros(image1.shape[0], 2, *image1.shape[-2:], device=image1.device)
        flow[:, 0] = SHIFT
        applies = torch.zeros(image1.shape[0], dtype=torch.bool, device=image1.device)
        applies[0] = True
        return flow, applies


@pytest.fixture
def known_shift():
    register_candidate(KnownShift)
    yield KnownShift
    CANDIDATES.pop(KnownShift.name)  # the registry as the other tests know it


def _moving_pair(b: int = 1, h: int = 64, w: int = 96):
    rng = np.random.default_rng(0)
    small = torch.from_numpy(rng.random((b, 3, h // 4, (w + 8) // 4))).float()
    wide = F.interpolate(small, size=(h, w + 8), mode="bicubic", align_corners=False).clamp(0, 1)
    s = int(SHIFT)
    return wide[..., s:s + w].contiguous(), wide[..., :w].contiguous()  # content moves SHIFT px right


def test_a_candidate_defined_in_one_file_runs_through_every_consumer(known_shift, tmp_path, capsys):
    # the estimator: it wins where the network is wrong, on the pair it applies to, and nowhere else
    x1, x2 = _moving_pair(2)
    est = nccflow.Estimator(StillNetwork(), device="cpu", precision="float32", classical=["known-shift"])
    flow = est.predict_batch(x1, x2).flow
    inner = (slice(None), slice(12, -12), slice(12, -12))
    assert torch.all(flow[0][inner][0] == SHIFT) and torch.all(flow[1] == 0)
    assert est.settings["classical"] == ["known-shift"] and est.classical == ("known-shift",)
    assert nccflow.Estimator(StillNetwork(), device="cpu", **est.settings).settings == est.settings
    # the words of the model cards
    assert describe_settings({"classical": ["known-shift"]}) == (
        "one pass at the input size; the chain and a shift of 3 px to the right chosen per pixel by local census error")
    # the command line: the flag takes it, with the built-in ones, and the estimator it builds runs it
    args = build_parser().parse_args(["infer", "a.png", "b.png", "--out", "o", "--classical", "dis,known-shift"])
    assert args.classical == ("dis", "known-shift")
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    write_image(a, (x1[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    write_image(b, (x2[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    out = tmp_path / "o"
    assert main(["infer", str(a), str(b), "--out", str(out), "--format", "flo", "--no-progress", "--device", "cpu",
                 "--pipeline", "network", "--classical", "known-shift"]) == 0
    assert read_flow(out / "a.flo")[0].shape == (64, 96, 2)
    # the corpus digest: the candidate is part of the settings its markers are made with
    from nccflow.inference.corpus import FlowStatistics

    with_it = FlowStatistics(tmp_path / "c1", estimator=est, label_free=False)
    without = FlowStatistics(tmp_path / "c2", estimator=nccflow.Estimator(StillNetwork(), device="cpu",
                                                                          precision="float32"), label_free=False)
    assert with_it.settings["classical"] == ["known-shift"] and with_it.digest != without.digest


def test_candidates_are_checked_by_name_and_their_requirements():
    with pytest.raises(ValueError, match=r"classical must name distinct candidates of \['dis', 'homography'\]"):
        InferenceSettings.from_options(classical=["known-shift"])  # not registered here
    with pytest.raises(ValueError, match="a candidate needs a new name"):
        register_candidate(type("Again", (Candidate,), {"name": "dis"}))
    with pytest.raises(ValueError, match="requires"):
        register_candidate(type("Orphan", (Candidate,), {"name": "orphan", "requires": ("nothing",),
                                                         "flow": lambda self, a, b, earlier: (a[:, :2], None)}))
    assert "orphan" not in CANDIDATES
    # in the registry's order whatever the order given
    assert InferenceSettings.from_options(classical=["homography", "dis"]).classical.names == ("dis", "homography")


@pytest.mark.parametrize("options", [
    {},
    {"max_side": 384, "coarse_to_fine": [192], "starts": ["zero", "global"], "classical": ["dis", "homography"],
     "colour_weight": 0.03, "homography_margins": [0.4, 0.15], "refine": True},
    {"mode": "resize", "size": (96, 128), "global_pass": 64, "starts": "global", "fuse": True,
     "refinement": {"levels": 3}},
])
def test_the_options_round_trip_through_the_stages(options):
    settings = InferenceSettings.from_options(32, **options)
    recorded = settings.options()
    assert set(recorded) == set(OPTIONS)
    assert InferenceSettings.from_options(32, **recorded) == settings
    assert settings.replace(32, fuse=not settings.fusion.on).fusion.on is not settings.fusion.on
    with pytest.raises(TypeError, match="unknown inference option"):
        InferenceSettings.from_options(32, **options, speed="fast")


def test_each_stage_describes_itself_in_the_cards_words():
    settings = InferenceSettings.from_options(max_side=384, coarse_to_fine=[192], starts=["zero", "global"],
                                              classical=["dis", "homography"], colour_weight=0.03,
                                              homography_margins=[0.4, 0.15], refine=True, fuse=True)
    assert settings.network.describe() == ("coarse-to-fine passes at 192 px, then at a longer side of at most 384 px,"
                                           " from zero and from the pair's dominant translation (phase correlation)")
    assert settings.choice.describe(settings).endswith(
        "the homography kept at a pixel unless DIS's cost there is below 0.6 times its own or a chain's below 0.85 "
        "times")
    assert settings.fusion.describe(settings) == ("fused per pixel with a single pass by local census error plus "
                                                  "0.03 x the colour difference")
    assert settings.refinement.describe(settings).startswith("refined at the input resolution")
    assert settings.describe() == "; ".join([settings.network.describe() + settings.choice.describe(settings),
                                             settings.fusion.describe(settings),
                                             settings.refinement.describe(settings)])


def _inference_options(parser: argparse.ArgumentParser, command: str) -> dict:
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    dests = {f.option for f in InferenceSettings.flags()}
    return {tuple(a.option_strings): (a.dest, a.help, a.type, a.choices, a.metavar, type(a).__name__)
            for a in sub._actions if a.dest in dests}


def test_every_command_that_infers_has_the_same_inference_flags():
    parser = build_parser()
    infer = _inference_options(parser, "infer")
    for command in ("eval", "submit", "corpus"):
        assert _inference_options(parser, command) == infer, command
    names = {s for strings in infer for s in strings}
    assert {f.name for f in InferenceSettings.flags()} <= names and {"--dis", "--no-dis"} <= names
    assert "--max-side" in names and "--pipeline" in names and "--resolution" in names
    # an option left out is the model's: it is absent from the parsed arguments, not None
    args = parser.parse_args(["infer", "a.png", "b.png", "--out", "o"])
    assert not any(hasattr(args, f.option) for f in InferenceSettings.flags())


def test_the_network_pipeline_is_the_shipped_networks_plain_pass(tmp_path):
    plain = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32", pipeline="network")
    default = nccflow.load_estimator("footage-cpu", device="cpu", precision="float32")
    assert plain.settings == {**default.settings, "coarse_to_fine": [], "starts": ["zero"], "classical": [],
                              "colour_weight": 0.0, "homography_margins": [0.0, 0.0], "refine": False}
    assert plain.inference.describe() == "one pass at a longer side of at most 384 px"
    # the caller's options still win over the pipeline
    assert nccflow.load_estimator("footage-cpu", device="cpu", pipeline="network", refine=True).refine is True
    with pytest.raises(ValueError, match="pipeline must be one of"):
        nccflow.load_estimator("footage-cpu", device="cpu", pipeline="fast")
    x1, x2 = _moving_pair(1, 48, 64)
    a, b = tmp_path / "a.png", tmp_path / "b.png"
    write_image(a, (x1[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    write_image(b, (x2[0].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8))
    assert main(["infer", str(a), str(b), "--out", str(tmp_path / "o"), "--format", "flo", "--no-progress",
                 "--device", "cpu", "--precision", "float32", "--pipeline", "network"]) == 0
    from nccflow.core.io import read_image

    expected = plain.predict(read_image(a), read_image(b)).flow
    assert np.array_equal(read_flow(tmp_path / "o" / "a.flo")[0], expected)


def test_inference_memory_reads_the_stages():
    from nccflow.inference.infer import BYTES_PER_INPUT_PIXEL, inference_memory
    from nccflow.inference.settings import NetworkBudget

    est = nccflow.Estimator(StillNetwork(), device="cpu", precision="float32", coarse_to_fine=[128],
                            starts=["zero", "global"], refine=True)
    budget = NetworkBudget(32, 100.0, est.batches_chains)
    network = est.inference.network.memory(448, 1024, 2, budget)
    assert network == 100.0 * 448 * 1024 * 2 * 2  # the final pass, the two chains as one batch, two pairs
    assert est.inference.refinement.memory(448, 1024, 2, budget) == 230.0 * 448 * 1024  # one pair at a time
    total = inference_memory(est, 448, 1024, 2)
    assert total > est.inference.refinement.memory(448, 1024, 2, budget) + BYTES_PER_INPUT_PIXEL * 448 * 1024 * 2


def test_a_candidate_without_its_flow_is_refused_at_registration():
    from nccflow.inference.candidates import CANDIDATES, Candidate, register_candidate

    class NoFlow(Candidate):
        name = "no-flow-here"

    with pytest.raises(ValueError, match="'no-flow-here' does not define flow"):
        register_candidate(NoFlow)
    assert "no-flow-here" not in CANDIDATES
    with pytest.raises(TypeError):
        NoFlow()
