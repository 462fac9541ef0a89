"""What bfloat16 inference changes in the shipped models' errors: EPE at float32 and at bfloat16, and the mean
distance between the two precisions' flows, on the real samples (``../shared/data/samples``, native resolution,
each model's default estimator options, as in the model cards) and on the built-in synthetic test split.

    python benchmarks/precision_accuracy.py

Output committed beside it: ``benchmarks/precision_accuracy.txt`` (this machine).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "experiments"))

from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

from nccflow import load_estimator  # noqa: E402
from nccflow.core.precision import BF16_CPU_FLAGS, cpu_flags  # noqa: E402
from nccflow.data import SyntheticFlow, from_spec  # noqa: E402
from nccflow.evaluation.evaluate import evaluate  # noqa: E402

MODELS = ("footage-cpu", "synthetic-cpu")


def flow_distance(a, b, dataset) -> float:
    """Mean over pixels and pairs of |flow_a - flow_b| (px)."""
    distances = []
    for i in range(len(dataset)):
        images = dataset[i]["images"]
        fa = a.predict_batch(images[0:1], images[1:2]).flow
        fb = b.predict_batch(images[0:1], images[1:2]).flow
        distances.append((fa - fb).norm(dim=1).mean().item())
    return float(np.mean(distances))


def main() -> None:
    sets = {name: from_spec(spec.format(SAMPLES)) for name, spec in SAMPLE_GROUPS.items()
            if Path(spec.split(":")[1].format(SAMPLES)).exists()}
    sets["synthetic test (64 pairs)"] = SyntheticFlow(64, seed=2000, size=(96, 128))
    print(f"# python benchmarks/precision_accuracy.py; {time.strftime('%Y-%m-%d')}; torch {torch.__version__}, "
          f"CPU, oneDNN bf16 {torch.ops.mkldnn._is_mkldnn_bf16_supported()}, the CPU's bfloat16 instructions "
          f"{sorted((cpu_flags() or frozenset()) & BF16_CPU_FLAGS) or 'none'} (none: emulated)")
    print("# EPE px (per-image mean) at float32 and bfloat16; |diff|: mean distance between the two flows, px")
    print(f"{'model':<15} {'set':<28} {'pairs':>5} {'EPE f32':>8} {'EPE bf16':>9} {'|diff|':>7}")
    for model in MODELS:
        reference = load_estimator(model, device="cpu")
        fast = load_estimator(model, device="cpu", precision="bfloat16")
        for name, ds in sets.items():
            e32 = evaluate(reference, ds, progress=False)["image"]["epe"]
            e16 = evaluate(fast, ds, progress=False)["image"]["epe"]
            print(f"{model:<15} {name:<28} {len(ds):>5} {e32:>8.3f} {e16:>9.3f} "
                  f"{flow_distance(reference, fast, ds):>7.3f}", flush=True)


if __name__ == "__main__":
    main()
