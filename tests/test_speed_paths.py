"""Every faster path against the straightforward one (issue 14): the banded cost volume against the 81-shift
loop (values and gradients, every layout and awkward width), the bfloat16 inference network against float32 at
Sintel size with the shipped default model, the channels-last layout of mixed-precision training against the
plain layout, and the trainer's single host synchronisation per step."""

import numpy as np
import pytest
import torch

from nccflow import Estimator, load_estimator
from nccflow.cli.main import build_parser
from nccflow.core.precision import (
    PRECISION_CHOICES,
    PRECISIONS,
    channels_last,
    fast_bfloat16,
    inference_network,
    network_input,
    resolve_precision,
)
from nccflow.data import SyntheticFlow
from nccflow.data.synthetic import SyntheticConfig
from nccflow.losses import LossConfig, UnsupervisedObjective
from nccflow.models import build_model, cost_volume, cost_volume_naive
from nccflow.models.cost_volume import TILE
from nccflow.training.config import load_config
from nccflow.training.trainer import Trainer

from .test_model_objective import TINY
from .test_trainer import TINY as TRAINER_TINY


@pytest.mark.parametrize("shape, r", [((1, 32, 7, 5), 4), ((2, 8, 6, 2 * TILE + 3), 4), ((1, 4, 5, 3), 2),
                                      ((3, 6, 9, TILE), 3), ((1, 3, 4, TILE), 9), ((2, 2, 3, 40), 1)])
@pytest.mark.parametrize("layout", [torch.contiguous_format, torch.channels_last])
def test_banded_cost_volume_equals_the_shift_loop(shape, r, layout):
    """Widths under, at and over a tile (padding columns), radii whose reach 2r exceeds a tile (r = 9),
    batches > 1; double precision, so any indexing slip shows far above rounding."""
    torch.manual_seed(0)
    f1, f2 = (torch.randn(shape, dtype=torch.float64).contiguous(memory_format=layout).requires_grad_()
              for _ in range(2))
    fast, slow = cost_volume(f1, f2, r), cost_volume_naive(f1, f2, r)
    assert fast.shape == slow.shape == (shape[0], (2 * r + 1) ** 2, *shape[2:])
    assert torch.allclose(fast, slow, atol=1e-12)
    weights = torch.randn_like(slow)
    fast_grads = torch.autograd.grad((fast * weights).sum(), (f1, f2))
    slow_grads = torch.autograd.grad((slow * weights).sum(), (f1, f2))
    for a, b in zip(fast_grads, slow_grads):
        assert torch.allclose(a, b, atol=1e-12)
    if layout == torch.channels_last and shape[1] > 1:  # the layout is kept for the next convolution
        assert fast.is_contiguous(memory_format=torch.channels_last)
        assert all(g.is_contiguous(memory_format=torch.channels_last) for g in fast_grads)


def test_banded_cost_volume_in_bfloat16_is_close_to_float32():
    torch.manual_seed(0)
    f1, f2 = torch.randn(2, 32, 28, 64), torch.randn(2, 32, 28, 64)
    ref = cost_volume_naive(f1, f2)
    low = cost_volume(f1.bfloat16().contiguous(memory_format=torch.channels_last), f2.bfloat16())
    assert low.dtype == torch.bfloat16
    assert (low.float() - ref).abs().max() < 0.02 * ref.abs().max()


def test_bfloat16_counts_as_fast_only_with_its_own_cpu_instructions():
    """On Linux the CPU's own feature flags decide: an AVX-512 CPU without AVX-512-BF16 or AMX (oneDNN calls bf16
    supported there, and emulates it) runs ``precision="auto"`` in float32."""
    from nccflow.core.precision import BF16_CPU_FLAGS, cpu_flags

    flags = cpu_flags()
    if flags is None:
        pytest.skip("no /proc/cpuinfo")
    cpu = torch.device("cpu")
    assert fast_bfloat16(cpu) == bool(flags & BF16_CPU_FLAGS)
    if "avx512f" in flags and not flags & BF16_CPU_FLAGS:
        assert resolve_precision("auto", cpu) == "float32"


def test_precision_choices_agree_and_are_checked():
    infer = build_parser()._subparsers._group_actions[0].choices["infer"]
    (option,) = [a for a in infer._actions if "--precision" in a.option_strings]
    assert tuple(option.choices) == PRECISION_CHOICES and PRECISION_CHOICES == ("auto", *PRECISIONS)
    cpu = torch.device("cpu")
    assert resolve_precision("auto", cpu) == ("bfloat16" if fast_bfloat16(cpu) else "float32")
    assert Estimator(build_model("pwc", **TINY), device="cpu").precision == resolve_precision("auto", cpu)
    model = build_model("pwc", **TINY).train()
    for precision in PRECISIONS:  # a channels-last copy in eval mode (bfloat16 for bfloat16), the model untouched
        net = inference_network(model, precision)
        weight = net.pyramid.levels[0][0][0].weight
        assert net is not model and not net.training and model.training
        assert weight.is_contiguous(memory_format=torch.channels_last) and not weight.is_contiguous()
        assert weight.dtype == getattr(torch, precision) and model.pyramid.levels[0][0][0].weight.is_contiguous()
    with pytest.raises(ValueError, match="precision must be one of"):
        Estimator(model, device="cpu", precision="float16")


def test_bfloat16_inference_follows_float32_at_sintel_size():
    """The shipped default model at 436x1024 (padded to 448x1024 by the estimator) on a built-in synthetic
    pair: the bfloat16 network's flow is float32, within a tenth of a pixel of the float32 flow on average,
    and the estimator's master model stays float32 and untouched."""
    pair = SyntheticFlow(1, seed=5, config=SyntheticConfig(size=(436, 1024)))[0]
    x1, x2 = pair["images"][0:1], pair["images"][1:2]
    # one pass (the default's coarse passes and per-pixel choice are the same code in both precisions)
    one_pass = {"coarse_to_fine": (), "starts": ("zero",), "classical": (), "max_side": None, "refine": False}
    reference = load_estimator("footage-cpu", device="cpu", precision="float32", **one_pass)
    fast = load_estimator("footage-cpu", device="cpu", precision="bfloat16", **one_pass)
    before = {k: v.clone() for k, v in fast.model.state_dict().items()}
    a, b = reference.predict_batch(x1, x2).flow, fast.predict_batch(x1, x2).flow
    assert b.dtype == torch.float32 and b.shape == a.shape == (1, 2, 436, 1024)
    difference = (a - b).norm(dim=1).mean().item()
    moving = a.norm(dim=1).mean().item()
    assert difference < 0.1 and moving > 1.0, (difference, moving)  # the flow is not trivially zero
    assert next(fast.network.parameters()).dtype == torch.bfloat16
    assert all(p.dtype == torch.float32 for p in fast.model.parameters())
    assert all(torch.equal(before[k], v) for k, v in fast.model.state_dict().items())
    visible = fast.predict_batch(x1, x2, occlusion=True).visible
    assert visible.shape == (1, 1, 436, 1024)
    small = pair["images"][0, :, :64, :96].permute(1, 2, 0).numpy()  # adaptation keeps the precision (any size)
    assert fast.adapt([small] * 2, steps=1, progress=False).precision == "bfloat16"


@pytest.mark.parametrize("amp", [False, True])
def test_channels_last_training_step_equals_the_plain_layout(amp):
    """The network with its weights and inputs in channels-last (what the trainer does under ``amp``) against
    the contiguous layout: all flow levels and the weight gradients of a smooth function of them, and the full
    objective's value, to float32 rounding. Under bfloat16 autocast the two layouts round differently (by how
    much depends on the CPU: oneDNN's native bfloat16 kernels or their emulation), so there each layout is held
    to the float32 reference instead: channels-last may not stray from it more than 1.5x as far as the plain
    layout does."""
    torch.manual_seed(0)
    plain = build_model("pwc", **TINY, level_dropout=0.0).train()
    fast = channels_last(build_model("pwc", **TINY, level_dropout=0.0).train())
    fast.load_state_dict(plain.state_dict())
    x1, x2 = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    probes = [torch.randn(2, 2, 64 // s, 96 // s) for s in (4, 8, 16, 32)]
    objective = UnsupervisedObjective(LossConfig(selfsup=0.6, selfsup_crop=16))
    results = []
    runs = [(plain, (x1, x2), False), (plain, (x1, x2), amp), (fast, (network_input(x1, fast), network_input(x2, fast)), amp)]
    for model, (a, b), autocast in runs:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            flows = model(a, b)
            total, _ = objective(model, a, b, step=10)
        smooth = sum((f * p).sum() for f, p in zip(flows, probes))
        grads = torch.autograd.grad(smooth, list(model.parameters()))
        results.append((total.detach(), torch.cat([f.flatten() for f in flows]).detach(),
                        torch.cat([g.flatten() for g in grads])))
    (t_ref, f_ref, g_ref), (t0, f0, g0), (t1, f1, g1) = results
    if not amp:
        assert (f0 - f1).norm() <= 1e-5 * f0.norm()
        assert (g0 - g1).norm() <= 1e-5 * g0.norm()
        assert torch.allclose(t0, t1, rtol=1e-5)
        return
    for ref, a, b in ((f_ref, f0, f1), (g_ref, g0, g1)):
        assert (b - ref).norm() <= 1.5 * (a - ref).norm() + 1e-3 * ref.norm()
        assert (b - ref).norm() <= 0.5 * ref.norm()  # and bfloat16 still approximates float32 (gradients: 0.34 here)
    assert abs(float(t1 - t_ref)) <= 1.5 * abs(float(t0 - t_ref)) + 3e-2 * abs(float(t_ref))


def test_amp_step_of_the_chairs_preset_at_its_real_size_follows_float32(tmp_path):
    """The chairs preset as it ships (UFlow-size network, 384x512) with self-supervision in force: the first
    training step under ``amp`` (channels-last, bfloat16) gives the objective of the float32 step to bfloat16
    precision, and both update the weights."""
    totals, weights = {}, {}
    for amp in (False, True):
        cfg = load_config("chairs", overrides=["data.train=synthetic:2:0", "data.synthetic.size=[384,512]",
                                               "data.val=", "data.workers=0", "tensorboard=false", "optim.steps=1",
                                               "selfsup_start_fraction=null", "loss.selfsup_start_step=0",
                                               f"amp={str(amp).lower()}", f"out_dir={tmp_path / str(amp)}"])
        trainer = Trainer(cfg, progress=False)
        try:
            before = trainer.model.decoders["2"].layers[0][0].weight.detach().clone()
            terms = trainer.train_step(next(iter(trainer.loader(1))))
            assert "selfsup" in terms and trainer.amp_dtype == (torch.bfloat16 if amp else None)
            totals[amp] = terms["total"].item()
            weights[amp] = (trainer.model.decoders["2"].layers[0][0].weight.detach() - before).norm().item()
        finally:
            trainer.close()
    assert totals[True] == pytest.approx(totals[False], rel=0.03), totals
    assert weights[False] > 0 and weights[True] > 0


def test_amp_training_resumes_exactly(tmp_path):
    """Channels-last weights and their Adam state survive a checkpoint: 3 steps in one go and 1 + 2 resumed
    under ``amp`` log the same losses (the third depends on the Adam moments saved after the first)."""
    def config(name, steps):
        return load_config("synthetic", overrides=[*TRAINER_TINY, "amp=true", f"optim.steps={steps}", "data.val=",
                                                   f"out_dir={tmp_path / name}"])

    from nccflow.training.trainer import train

    full = train(config("full", 3), progress=False)
    with Trainer(config("split", 3), progress=False) as trainer:
        trainer.run(max_steps=1)
    resumed = train(config("split", 3), resume=True, progress=False)
    a = [r["total"] for r in full.history if "total" in r]
    b = [r["total"] for r in resumed.history if "total" in r]
    assert resumed.step == 3 and len(a) == 3 and b[-2:] == pytest.approx(a[-2:], rel=1e-5)


def test_trainer_amp_runs_channels_last_with_one_sync_per_step(tmp_path):
    cfg = load_config("synthetic", overrides=[*TRAINER_TINY, "optim.steps=1", "amp=true", f"out_dir={tmp_path}"])
    trainer = Trainer(cfg, progress=False)
    try:
        conv = trainer.model.pyramid.levels[0][0][0].weight
        assert conv.is_contiguous(memory_format=torch.channels_last) and not conv.is_contiguous()
        terms = trainer.train_step(next(iter(trainer.loader(1))))
        assert trainer.host_terms == pytest.approx({k: v.item() for k, v in terms.items()})
        assert torch.isfinite(terms["total"])
    finally:
        trainer.close()


def test_cli_precision_bfloat16_infer_and_eval(tmp_path, capsys):
    """``--precision bfloat16`` with the default model: infer writes the flow of a real-size (436x1024) pair
    close to the float32 one; eval records the precision; a wrong value is one clear line."""
    from nccflow.cli.main import main
    from nccflow.core.io import read_flow, write_image

    sample = SyntheticFlow(1, seed=3, config=SyntheticConfig(size=(436, 1024)))[0]
    pair, truth = sample["images"], sample["flow"].permute(1, 2, 0).numpy()
    for t in range(2):
        write_image(tmp_path / f"f_{t}.png", (pair[t].permute(1, 2, 0).numpy() * 255).round().astype("uint8"))
    flows = {}
    for precision in PRECISIONS:
        out = tmp_path / precision
        assert main(["infer", str(tmp_path / "f_0.png"), str(tmp_path / "f_1.png"), "--out", str(out), "--format", "flo",
                     "--precision", precision, "--no-progress"]) == 0
        flows[precision] = read_flow(out / "f_0.flo")[0]
    assert flows["bfloat16"].shape == (436, 1024, 2)
    # The default path (chains from two starts, a per-pixel choice between them, the refinement) carries
    # bfloat16's differences from pass to pass and lets the choice flip where the two starts explain the pair
    # about equally well; the refinement, started from slightly different flows, settles elsewhere in places where
    # the flow is wrong anyway. Measured here: the median pixel moves by 0.02 px, 13 % of the pixels by more than
    # 1 px (2 % without the refinement), and the error against the ground truth by 0.02 px (17.84 -> 17.87).
    difference = abs(flows["bfloat16"] - flows["float32"])
    far = float((np.linalg.norm(flows["bfloat16"] - flows["float32"], axis=2) > 1).mean())
    epe = {k: float(np.linalg.norm(v - truth, axis=2).mean()) for k, v in flows.items()}
    assert np.median(difference) < 0.1 and far < 0.2, (np.median(difference), far)
    assert abs(epe["bfloat16"] - epe["float32"]) < 0.1, epe
    assert main(["eval", "--data", "synthetic:2:5", "--out", str(tmp_path / "eval"), "--precision", "bfloat16",
                 "--no-progress"]) == 0
    import json

    assert json.loads((tmp_path / "eval" / "results.json").read_text())["synthetic:2:5"]["precision"] == "bfloat16"
    capsys.readouterr()
    with pytest.raises(SystemExit) as stop:  # argparse's exit, as for every bad argument
        main(["infer", str(tmp_path / "f_0.png"), str(tmp_path / "f_1.png"), "--out", str(tmp_path / "x"),
              "--precision", "half"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--precision" in err[0] and "bfloat16" in err[0]
