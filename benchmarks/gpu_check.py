"""The GPU check of the paper-scale recipes, in one command of a few minutes (issue 11):

    python benchmarks/gpu_check.py --out $OUT            # on a CUDA machine
    python benchmarks/gpu_check.py --quick --out /tmp/g  # a smoke run of the script itself, on any machine

1. the CUDA tests (``tests/test_cuda.py``: every custom autograd function against the CPU, forward and
   backward; mixed precision; export of a CUDA model);
2. one full training step (both directions, all losses; without and with self-supervision) of each paper
   preset at its real training size, float32 and bfloat16, batch 1: median time per step and peak memory;
3. inference of the UFlow-size network at 448x1024, batch 1 and 8, float32 and bfloat16: pairs per second;
4. a 200-step Chairs-preset run on built-in synthetic data at 384x512 (must lower the loss): steps per second.

Writes ``gpu_check.json`` (and prints it) under ``--out``; numbers belong to the device named in it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from _timing import time_call  # noqa: E402

from nccflow.core.precision import channels_last, inference_network, network_input  # noqa: E402
from nccflow.losses import UnsupervisedObjective  # noqa: E402
from nccflow.models import build_model  # noqa: E402
from nccflow.training.config import load_config  # noqa: E402
from nccflow.training.trainer import train  # noqa: E402


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"CPU ({platform.processor() or platform.machine()}, {torch.get_num_threads()} threads)"


def peak_mib(device: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(device) / 2**20 if device.type == "cuda" else None


def cuda_tests() -> dict:
    t = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", str(ROOT / "tests" / "test_cuda.py"), "-p",
                           "no:cacheprovider"], capture_output=True, text=True, cwd=ROOT)
    return {"returncode": proc.returncode, "summary": proc.stdout.strip().splitlines()[-1:],
            "seconds": time.perf_counter() - t, "tail": proc.stdout[-2000:] if proc.returncode else ""}


def training_step(preset: str, device: torch.device, dtype: torch.dtype | None, selfsup: bool, quick: bool) -> dict:
    cfg = load_config(preset)
    size = (64, 128) if quick else tuple(cfg.augment.geometric.resize_to)
    loss = dataclasses.replace(cfg.loss, selfsup_start_step=0 if selfsup else 10**9, selfsup_ramp_steps=0,
                               **({"selfsup_crop": 8} if quick else {}))
    torch.manual_seed(0)
    model = build_model(cfg.model.name, **cfg.model.options).to(device).train()
    opt = torch.optim.Adam(model.parameters(), lr=cfg.optim.lr)
    objective = UnsupervisedObjective(loss)
    a, b = torch.rand(1, 3, *size, device=device), torch.rand(1, 3, *size, device=device)
    if dtype is not None:  # as the trainer runs amp
        channels_last(model)
        a, b = network_input(a, model), network_input(b, model)

    def step():
        with torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            total, _ = objective(model, a, b, 1)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    seconds = time_call(step, repeats=2 if quick else 10, warmup=1 if quick else 3)
    return {"preset": preset, "size": list(size), "dtype": str(dtype or torch.float32).replace("torch.", ""),
            "selfsup": selfsup, "seconds_per_step": seconds, "steps_per_s": 1 / seconds,
            "peak_memory_mib": peak_mib(device)}


def inference(device: torch.device, batch: int, dtype: torch.dtype | None, quick: bool) -> dict:
    size = (64, 128) if quick else (448, 1024)
    model = build_model("pwc").to(device).eval()
    autocast = dtype is not None and dtype != torch.bfloat16  # float16: autocast; bfloat16: Estimator's path
    if dtype == torch.bfloat16:
        model = inference_network(model, "bfloat16")
    a, b = (network_input(torch.rand(batch, 3, *size, device=device), model) for _ in range(2))

    def run():
        with torch.no_grad(), torch.autocast(device.type, dtype=dtype or torch.float32, enabled=autocast):
            model(a, b)

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    seconds = time_call(run, repeats=2 if quick else 10, warmup=1 if quick else 3)
    return {"size": list(size), "batch": batch, "dtype": str(dtype or torch.float32).replace("torch.", ""),
            "seconds": seconds, "pairs_per_s": batch / seconds, "peak_memory_mib": peak_mib(device)}


def short_run(out: Path, device: torch.device, quick: bool) -> dict:
    steps = 6 if quick else 200
    size = "[64,128]" if quick else "[384,512]"
    cfg = load_config("chairs", overrides=["data.train=synthetic:2000:0", "data.val=", f"data.synthetic.size={size}",
                                           f"optim.steps={steps}", "log_every=1", "checkpoint_every=0",
                                           "tensorboard=false", f"out_dir={out / 'chairs-synthetic'}",
                                           f"device={device.type}", "augment.geometric.resize_to=null",
                                           f"loss.selfsup_crop={8 if quick else 64}"])
    t = time.perf_counter()
    result = train(cfg, progress=False, overwrite="delete")  # a rerun of the check replaces its own run
    seconds = time.perf_counter() - t
    totals = [r["total"] for r in result.history if "total" in r]
    k = max(1, len(totals) // 10)
    first, last = sum(totals[:k]) / k, sum(totals[-k:]) / k
    rates = [r["steps_per_s"] for r in result.history if "steps_per_s" in r][len(totals) // 4:]
    return {"steps": steps, "size": size, "wall_seconds": seconds, "loss_first_10pct": first,
            "loss_last_10pct": last, "loss_lowered": last < first,
            "steps_per_s_median": sorted(rates)[len(rates) // 2] if rates else None}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", default="benchmarks/results")
    parser.add_argument("--quick", action="store_true", help="tiny sizes and few repeats: checks the script runs")
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(args.device)
    bf16 = torch.bfloat16 if device.type == "cpu" or torch.cuda.is_bf16_supported() else torch.float16
    report = {"device": device_name(device), "torch": torch.__version__, "quick": args.quick,
              "command": " ".join(sys.argv)}
    t0 = time.perf_counter()
    if device.type == "cuda":
        report["cuda_tests"] = cuda_tests()
    report["training_step"] = [training_step(p, device, dt, ss, args.quick) for p in ("chairs", "sintel", "kitti")
                               for dt in (None, bf16) for ss in (False, True)]
    report["inference"] = [inference(device, bs, dt, args.quick) for bs in (1, 8) for dt in (None, bf16)]
    report["chairs_synthetic_run"] = short_run(out, device, args.quick)
    report["total_seconds"] = time.perf_counter() - t0
    (out / "gpu_check.json").write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
