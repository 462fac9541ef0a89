"""Speed of inference and of a training step: this tree against a baseline revision, measured in one run.

    python benchmarks/speed.py [--baseline REV] [--repeats 5] [--device cpu] [--only SUBSTRING ...]

The baseline revision (default: the last commit before the speed work of issue 14) is checked out in a
temporary git worktree. One worker process per tree imports its own ``nccflow`` and keeps each case built; the
parent asks them in turn, case by case and repeat by repeat (baseline then current, current then baseline, ...),
so both trees see the same machine state and the ratios are fair on a shared, noisy machine. Each case is warmed up once per
worker; the table gives the median of ``--repeats`` timed calls and the ratio current / baseline.

Cases (random inputs; the UFlow-size PWC-Net unless it says "small", the size of the shipped CPU models):

* inference at 448x1024, batch 1 and batch 8 (pairs per second), float32 and bfloat16; the small model (the
  shipped ones) at batch 1. The baseline's
  bfloat16 is the only way it had: ``torch.autocast`` around the float32 network; a tree with
  ``nccflow.core.precision`` runs ``Estimator(precision="bfloat16")``'s network (bfloat16 weights, channels-last).
* one full training step at 384x512, batch 1 (both directions, census, smoothness, both geometric losses,
  self-supervision with teacher and student passes, backward, Adam), float32 with and without
  self-supervision, and under ``train.amp`` (bfloat16 autocast; a tree with ``nccflow.core.precision`` also puts
  the network and its inputs in channels-last, as its trainer does).
* the small model with the ``footage`` preset's objective at its training size (256x384 crops, batch 2):
  steps per second with self-supervision off (the first 70 % of that recipe) and on, float32 and amp.

Output committed beside it: ``benchmarks/speed.txt`` (this machine), and the same script's run on a GPU
where one was available (``benchmarks/gpu_check.py`` runs it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BASELINE = "1459960"  # the last commit before issue 14's speed work
UFLOW_STEP = (384, 512)
INFER = (448, 1024)
FOOTAGE_STEP = (256, 384, 2)

# name: (kind, options)
CASES = {
    "inference 448x1024 b1 float32": ("infer", {"batch": 1, "precision": "float32"}),
    "inference 448x1024 b1 bfloat16": ("infer", {"batch": 1, "precision": "bfloat16"}),
    "inference 448x1024 b8 float32": ("infer", {"batch": 8, "precision": "float32"}),
    "inference 448x1024 b8 bfloat16": ("infer", {"batch": 8, "precision": "bfloat16"}),
    "small inference 448x1024 b1 float32": ("infer", {"batch": 1, "precision": "float32", "small": True}),
    "small inference 448x1024 b1 bfloat16": ("infer", {"batch": 1, "precision": "bfloat16", "small": True}),
    "train step 384x512 float32": ("train", {"selfsup": True, "amp": False}),
    "train step 384x512 float32, no self-sup": ("train", {"selfsup": False, "amp": False}),
    "train step 384x512 amp (bf16)": ("train", {"selfsup": True, "amp": True}),
    "small footage step 256x384 b2 float32, no self-sup": ("small", {"selfsup": False, "amp": False}),
    "small footage step 256x384 b2 float32": ("small", {"selfsup": True, "amp": False}),
    "small footage step 256x384 b2 amp (bf16)": ("small", {"selfsup": True, "amp": True}),
}


# ------------------------------------------------------------------------------------------- worker side
def _sync(device):
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _has_precision() -> bool:
    """Whether the imported nccflow has :mod:`nccflow.core.precision` (the trees before issue 14 do not)."""
    import importlib.util

    return importlib.util.find_spec("nccflow.core.precision") is not None


def _inference_case(device, batch: int, precision: str, small: bool = False):
    import torch

    from nccflow.models import build_model
    from nccflow.training.config import load_config

    torch.manual_seed(0)
    options = load_config("footage").model.options if small else {}
    model = build_model("pwc", **options).to(device).eval()
    x1, x2 = (torch.rand(batch, 3, *INFER, device=device) for _ in range(2))
    if _has_precision():
        from nccflow.core.precision import inference_network, network_input

        net = inference_network(model, precision)
        x1, x2 = network_input(x1, net), network_input(x2, net)
        autocast = False
    else:  # the baseline had float32 only, and autocast around it
        net, autocast = model, precision == "bfloat16"

    def run():
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=autocast):
            net(x1, x2)
    return run


def _step_case(device, model, loss, h: int, w: int, batch: int, amp: bool):
    """One optimisation step as the trainer takes it (``Trainer.train_step`` without the data loader)."""
    import torch

    from nccflow.losses import UnsupervisedObjective

    objective = UnsupervisedObjective(loss)
    optimiser = torch.optim.Adam(model.parameters(), 1e-4)
    x1, x2 = (torch.rand(batch, 3, h, w, device=device) for _ in range(2))
    if _has_precision() and amp:
        from nccflow.core.precision import channels_last, network_input

        channels_last(model)
        x1, x2 = network_input(x1, model), network_input(x2, model)

    def run():
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            total, _ = objective(model, x1, x2, step=1000)
        optimiser.zero_grad(set_to_none=True)
        total.backward()
        optimiser.step()
    return run


def build_case(name: str, device):
    import torch

    from nccflow.losses import LossConfig
    from nccflow.models import build_model
    from nccflow.training.config import load_config

    kind, opt = CASES[name]
    torch.manual_seed(0)
    if kind == "infer":
        return _inference_case(device, opt["batch"], opt["precision"], opt.get("small", False))
    if kind == "train":
        loss = LossConfig(selfsup=0.6 if opt["selfsup"] else 0.0, selfsup_start_step=0)
        return _step_case(device, build_model("pwc").to(device).train(), loss, *UFLOW_STEP, 1, opt["amp"])
    cfg = load_config("footage")
    loss = dataclasses.replace(cfg.loss, selfsup=0.6 if opt["selfsup"] else 0.0, selfsup_start_step=0,
                               selfsup_ramp_steps=0)
    model = build_model(cfg.model.name, **cfg.model.options).to(device).train()
    return _step_case(device, model, loss, *FOOTAGE_STEP, opt["amp"])


def worker(device_name: str) -> None:
    """Answer case names from stdin with one JSON line each: the seconds of one call (the first call of a
    case is a warm-up, run before it is timed)."""
    import torch

    device = torch.device(device_name)
    built = {}
    for line in sys.stdin:
        name = line.strip()
        if name not in built:
            built[name] = build_case(name, device)
            built[name]()
        _sync(device)
        t = time.perf_counter()
        built[name]()
        _sync(device)
        print(json.dumps({"case": name, "seconds": time.perf_counter() - t}), flush=True)


# ------------------------------------------------------------------------------------------- parent side
class Worker:
    def __init__(self, tree: str, src: Path, device: str) -> None:
        env = dict(os.environ, PYTHONPATH=str(src))
        self.proc = subprocess.Popen([sys.executable, __file__, "--worker", tree, "--device", device],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd="/")

    def time(self, case: str) -> float:
        self.proc.stdin.write(case + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker died on case {case!r}")
        return json.loads(line)["seconds"]

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def baseline_tree(rev: str, where: Path) -> Path:
    subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", str(where), rev], check=True,
                   capture_output=True)
    return where / "src"


def revision() -> str:
    """The checked-out commit of this tree, marked ``-dirty`` with uncommitted changes."""
    out = subprocess.run(["git", "-C", str(ROOT), "describe", "--always", "--dirty"], capture_output=True, text=True)
    return out.stdout.strip() or "unknown"


def machine(device: str) -> str:
    import torch

    if device.startswith("cuda"):
        return f"{torch.cuda.get_device_name(0)}, torch {torch.__version__}"
    cpu = "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return (f"{cpu} ({platform.machine()}), {os.cpu_count()} cores, {torch.get_num_threads()} torch threads, "
            f"torch {torch.__version__}, oneDNN bf16: {torch.ops.mkldnn._is_mkldnn_bf16_supported()}")


def report(times: dict, names: list[str], rev: str, device: str, repeats: int) -> str:
    lines = [f"# python benchmarks/speed.py --repeats {repeats} --device {device}; "
             f"{time.strftime('%Y-%m-%d')}; {machine(device)}; current tree: {revision()}",
             f"# baseline: revision {rev}; median of {repeats} calls after one warm-up, trees interleaved "
             "(which goes first alternates)",
             f"{'case':<52} {'baseline s':>10} {'current s':>10} {'ratio':>6}"]
    med = {k: {t: statistics.median(v) for t, v in per.items()} for k, per in times.items()}
    for name in names:
        b, c = med[name]["baseline"], med[name]["current"]
        lines.append(f"{name:<52} {b:>10.3f} {c:>10.3f} {c / b:>6.2f}")
    lines.append("derived:")
    for name in names:
        kind, opt = CASES[name]
        if kind == "infer" and opt["batch"] > 1:
            lines.append(f"  {name}: {opt['batch'] / med[name]['baseline']:.2f} -> "
                         f"{opt['batch'] / med[name]['current']:.2f} pairs/s")
        if kind == "small":
            lines.append(f"  {name}: {1 / med[name]['baseline']:.2f} -> {1 / med[name]['current']:.2f} steps/s")
    f32 = "inference 448x1024 b1 float32"
    if f32 in med and "inference 448x1024 b1 bfloat16" in med:
        lines.append(f"  bfloat16 inference against the baseline's float32: "
                     f"{med['inference 448x1024 b1 bfloat16']['current'] / med[f32]['baseline']:.2f}x the time")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--baseline", default=BASELINE, help="git revision to compare with")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--only", nargs="+", help="run only the cases whose name contains one of these")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        return worker(args.device)
    names = [n for n in CASES if not args.only or any(s in n for s in args.only)]
    times = {n: {"baseline": [], "current": []} for n in names}
    with tempfile.TemporaryDirectory() as tmp:
        workers = {"baseline": Worker("baseline", baseline_tree(args.baseline, Path(tmp) / "base"), args.device),
                   "current": Worker("current", ROOT / "src", args.device)}
        try:
            for name in names:
                for repeat in range(args.repeats):
                    # Alternate which tree goes first, so that neither always runs right after the other.
                    order = list(workers.items()) if repeat % 2 == 0 else list(workers.items())[::-1]
                    for tree, w in order:
                        times[name][tree].append(w.time(name))
                print(f"  {name}: {statistics.median(times[name]['baseline']):.3f} -> "
                      f"{statistics.median(times[name]['current']):.3f} s", file=sys.stderr, flush=True)
        finally:
            for w in workers.values():
                w.close()
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(Path(tmp) / "base")],
                           capture_output=True)
    print(report(times, names, args.baseline, args.device, args.repeats))


if __name__ == "__main__":
    main()
