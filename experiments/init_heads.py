"""Is nccflow's deviation from UFlow's initialisation worth keeping on the CPU preset? (issue 15)

    python experiments/init_heads.py [--steps 800] [--out runs/init-heads]

Trains the ``synthetic`` preset (96x128 built-in data, small PWC-Net) three times from the same seed, changing
only how the network starts: nccflow 0.1's (dense flow head, PyTorch's initialisation, zero-initialised flow
heads, the preset's setting), UFlow's (head on the context, Glorot-uniform weights, zero biases) and UFlow's
with zero-initialised heads. Reports the validation EPE of the untrained network and during training, the
EPE on a held-out synthetic test split, and the mean predicted flow at the start, into
``docs/init-heads.json`` (resumable: finished variants are kept).
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
from pathlib import Path

import torch

from nccflow.data import SyntheticFlow
from nccflow.evaluation.evaluate import evaluate
from nccflow.inference.estimator import Estimator
from nccflow.models import build_model
from nccflow.models.checkpoint import load_checkpoint, model_from_checkpoint
from nccflow.training.config import load_config
from nccflow.training.trainer import train

OUT = Path(__file__).resolve().parents[1] / "docs" / "init-heads.json"
VARIANTS = {
    "nccflow-0.1 (dense head, torch init, zero heads)": {"flow_head": "dense", "init": "torch", "zero_heads": True},
    "uflow (context head, glorot)": {"flow_head": "context", "init": "glorot", "zero_heads": False},
    "uflow + zero heads": {"flow_head": "context", "init": "glorot", "zero_heads": True},
}


def run(name: str, options: dict, steps: int, out: Path, test) -> dict:
    overrides = [f"optim.steps={steps}", f"out_dir={out}", "val_every=100", "checkpoint_every=200",
                 "tensorboard=false", "data.workers=1"] + [f"model.options.{k}={str(v).lower()}" for k, v in options.items()]
    cfg = load_config("synthetic", overrides=overrides)
    torch.manual_seed(cfg.seed)
    start = build_model(cfg.model.name, **cfg.model.options).eval()
    first = test[0]["images"]
    with torch.no_grad():
        mean_flow = float(4 * start(first[0:1], first[1:2])[0].norm(dim=1).mean())
    untrained = evaluate(Estimator(start, device="cpu"), test, progress=False)["image"]["epe"]
    result = train(cfg, resume=bool(list((out / "checkpoints").glob("step_*.pt"))), progress=False)
    model = model_from_checkpoint(load_checkpoint(result.last_checkpoint))
    curve = [(r["step"], r["val"]["synthetic"]["epe"]) for r in result.history if "val" in r]
    final = evaluate(Estimator(model, device="cpu"), test, progress=False)["image"]["epe"]
    return {"variant": name, "options": options, "steps": steps, "start_mean_flow_px": mean_flow,
            "untrained_test_epe": untrained, "test_epe": final, "val_curve": curve}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--out", default="runs/init-heads")
    parser.add_argument("--test-pairs", type=int, default=64)
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING)
    torch.set_num_threads(1)
    done = json.loads(OUT.read_text()) if OUT.is_file() else {"records": []}
    done["records"] = [r for r in done["records"] if r["steps"] == args.steps]
    test = SyntheticFlow(args.test_pairs, seed=3000, size=(96, 128))
    for i, (name, options) in enumerate(VARIANTS.items()):
        if any(r["variant"] == name for r in done["records"]):
            continue
        done["records"].append(run(name, options, args.steps, Path(args.out) / f"v{i}", test))
        done["machine"] = f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} thread, torch {torch.__version__}"
        done["command"] = f"python experiments/init_heads.py --steps {args.steps} --test-pairs {args.test_pairs}"
        OUT.write_text(json.dumps(done, indent=2))
        print(json.dumps(done["records"][-1]))


if __name__ == "__main__":
    main()
