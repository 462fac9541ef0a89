"""CUDA against the CPU: every custom autograd function forward and backward, mixed precision, a training step
and export on the GPU. Skipped where there is no CUDA (``benchmarks/gpu_check.py`` runs them on a GPU)."""

import pytest
import torch

from nccflow.inference.export import export_onnx, export_program
from nccflow.losses import LossConfig, UnsupervisedObjective, non_blocking_loss, non_intersection_loss
from nccflow.losses.photometric import census_loss
from nccflow.models import build_model, cost_volume
from nccflow.training.trainer import amp_dtype

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
TINY = dict(channels=8, decoder_widths=(16, 16, 8, 8, 8), refine_widths=(16, 16, 8, 8, 8, 8))


def _both(fn, *inputs):
    """fn's value and the gradients of the inputs that require them, on the CPU and on CUDA (float32)."""
    out = []
    for device in ("cpu", "cuda"):
        xs = [x.detach().to(device).requires_grad_(x.requires_grad) for x in inputs]
        value = fn(*xs)
        grads = torch.autograd.grad(value.sum(), [x for x in xs if x.requires_grad])
        out.append((value.detach().cpu(), [g.cpu() for g in grads]))
    return out


def _close(cpu, gpu, rtol=1e-4, atol=1e-5):
    assert torch.allclose(cpu[0], gpu[0], rtol=rtol, atol=atol)
    for a, b in zip(cpu[1], gpu[1]):
        assert torch.allclose(a, b, rtol=rtol, atol=atol)


@pytest.mark.parametrize("width", [32, 37])  # whole row tiles, and a padded last tile
def test_cost_volume_on_cuda_equals_cpu(width):
    g = torch.Generator().manual_seed(0)
    f1 = torch.randn(2, 16, 24, width, generator=g, requires_grad=True)
    f2 = torch.randn(2, 16, 24, width, generator=g, requires_grad=True)
    _close(*_both(lambda a, b: cost_volume(a, b, 4), f1, f2))


NETWORK_ALONE = dict(coarse_to_fine=(), starts=("zero",), classical=(), fuse=False, refine=False)
BFLOAT16_MUTATIONS = (
    "the CPU reference's precision='float32' -> 'auto' (bfloat16 on AVX-512-BF16/AMX CPUs: two bfloat16 flows "
    "compared)",
    "drop **NETWORK_ALONE from both estimators (footage-cpu's pipeline: DIS and the refinement at the input "
    "resolution pull both flows together and hide the network's error)",
)


def test_bfloat16_estimator_on_cuda_follows_float32_on_the_cpu():
    """The shipped default model's network alone (one pass from zero flow, no classical candidate, no fusion, no
    refinement) at Sintel size: the CUDA bfloat16 network within a tenth of a pixel of the CPU float32 network on
    average. Both precisions are pinned (never ``auto``) and both estimators say they run the network alone, so
    the figure compares bfloat16 with float32 and nothing else; see ``BFLOAT16_MUTATIONS``."""
    from nccflow import load_estimator
    from nccflow.evaluation.evaluate import inference_label

    g = torch.Generator().manual_seed(3)
    x1 = torch.rand(1, 3, 436, 1024, generator=g)
    x2 = torch.roll(x1, shifts=(2, 3), dims=(2, 3))
    cpu = load_estimator("footage-cpu", device="cpu", precision="float32", **NETWORK_ALONE)
    gpu = load_estimator("footage-cpu", device="cuda", precision="bfloat16", **NETWORK_ALONE)
    assert cpu.precision == "float32" and gpu.precision == "bfloat16"
    assert inference_label(cpu.settings).startswith("network alone") and inference_label(gpu.settings).startswith(
        "network alone")
    assert next(gpu.network.parameters()).dtype == torch.bfloat16
    reference = cpu.predict_batch(x1, x2).flow
    fast = gpu.predict_batch(x1, x2).flow.cpu()
    error = (reference - fast).norm(dim=1).mean()
    assert 0 < error < 0.1  # bfloat16 changes the flow (a zero difference would mean float32 ran twice)


def test_census_on_cuda_equals_cpu():
    g = torch.Generator().manual_seed(1)
    a = torch.rand(2, 3, 40, 48, generator=g)
    b = torch.rand(2, 3, 40, 48, generator=g, requires_grad=True)
    mask = (torch.rand(2, 1, 40, 48, generator=g) > 0.2).float()
    _close(*_both(lambda x, y, m: census_loss(x, y, m), a, b, mask))


@pytest.mark.parametrize("penalty", ["paper", "released"])
def test_geometric_losses_on_cuda_equal_cpu(penalty):
    g = torch.Generator().manual_seed(2)
    flow = (3 * torch.randn(2, 2, 32, 40, generator=g)).requires_grad_(True)
    image = torch.rand(2, 3, 32, 40, generator=g)
    mask = torch.rand(2, 1, 32, 40, generator=g)
    _close(*_both(lambda f, i, m: non_intersection_loss(f, i, m, penalty=penalty), flow, image, mask))
    _close(*_both(lambda f, m: non_blocking_loss(f, m, penalty=penalty), flow, mask))


def test_mixed_precision_step_on_cuda():
    """One objective under CUDA autocast against float32 on the same network and draws: the loss within 2 %,
    and a gradient for *every* parameter (none missing), finite, and along the float32 gradient (the unscaled
    mixed-precision gradient within 10 % of it in norm, cosine > 0.99)."""
    device = torch.device("cuda")
    dtype = amp_dtype(device, True)
    assert dtype in (torch.bfloat16, torch.float16)
    model = build_model("pwc", level_dropout=0.0, **TINY).to(device).train()
    g = torch.Generator(device=device).manual_seed(0)
    a = torch.rand(1, 3, 128, 128, device=device, generator=g)
    b = torch.roll(a, shifts=(2, 3), dims=(2, 3))
    objective = UnsupervisedObjective(LossConfig(selfsup_start_step=0, selfsup_crop=16))
    params = list(model.parameters())
    ref, _ = objective(model, a, b, 10)
    reference = torch.autograd.grad(ref, params)
    scaler = torch.amp.GradScaler("cuda", enabled=dtype == torch.float16)
    with torch.autocast("cuda", dtype=dtype):
        total, _ = objective(model, a, b, 10)
    assert total.dtype == torch.float32 and total.item() == pytest.approx(ref.item(), rel=0.02)
    scaler.scale(total).backward()
    assert all(p.grad is not None for p in params)
    grads = [p.grad / scaler.get_scale() for p in params]
    assert all(torch.isfinite(gr).all() for gr in grads)
    flat, flat_ref = torch.cat([gr.flatten() for gr in grads]), torch.cat([gr.flatten() for gr in reference])
    assert flat_ref.norm() > 0
    assert (flat - flat_ref).norm() < 0.1 * flat_ref.norm()
    assert torch.nn.functional.cosine_similarity(flat, flat_ref, dim=0) > 0.99


def test_export_of_a_cuda_model(tmp_path):
    model = build_model("pwc", **TINY).cuda().eval()
    res = export_program(model, tmp_path / "m.pt2", (64, 96))
    assert res["device"].startswith("cuda") and res["max_abs_diff"] < 1e-3
    pytest.importorskip("onnxruntime")
    res = export_onnx(model, tmp_path / "m.onnx", (64, 96))
    assert res["max_abs_diff"] < 1e-3
