"""Wall time of the default adaptation (``Estimator.adapt`` / ``nccflow infer --adapt``) on a 1024x436 pair.

Loads the shipped ``footage-cpu`` model and adapts it with the default :class:`nccflow.inference.adapt.AdaptConfig` on
the Sintel alley_1 sample pair (1024x436) of ../shared/data/samples, or on a random pair of that size where the
samples are absent; three runs, each from the shipped model, median reported, with the model load and the
first inference, at each precision of the estimator (float32, and bfloat16: mixed-precision adaptation, see
:mod:`nccflow.inference.adapt`), with the EPE of the adapted model on that pair. Target: at most 60 s on the 2-core
development machine. Run as ``python benchmarks/adapt.py``.
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nccflow import load_estimator
from nccflow.core.io import read_image
from nccflow.core.precision import PRECISIONS
from nccflow.data import from_spec
from nccflow.evaluation.evaluate import evaluate
from nccflow.inference.adapt import AdaptConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from paths import SAMPLES  # noqa: E402


def frames() -> tuple[list[np.ndarray], str]:
    scene = SAMPLES / "Sintel" / "training" / "clean" / "alley_1"
    if scene.is_dir():
        return [read_image(scene / "frame_0002.png"), read_image(scene / "frame_0003.png")], "Sintel clean alley_1 2-3"
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (436, 1024, 3), dtype=np.uint8) for _ in range(2)], "random pair"


def epe_after(adapted) -> float | None:
    """EPE of the adapted estimator on the Sintel clean sample (its ground truth), None without the samples."""
    root = SAMPLES / "Sintel"
    if not root.is_dir():
        return None
    return evaluate(adapted, from_spec(f"sintel-clean:{root}:training"), progress=False)["image"]["epe"]


def main() -> None:
    pair, source = frames()
    config = AdaptConfig()
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch "
          f"{torch.__version__}")
    print(f"pair: {source}, {pair[0].shape[1]}x{pair[0].shape[0]}; default budget: {config.steps} steps; the two "
          "precisions alternate run by run")
    runs = {p: {"total": [], "adapt": []} for p in PRECISIONS}
    for _ in range(3):
        for precision in PRECISIONS:
            t0 = time.perf_counter()
            est = load_estimator("footage-cpu", device="cpu", precision=precision)
            t1 = time.perf_counter()
            adapted = est.adapt(pair, progress=False)
            t2 = time.perf_counter()
            adapted.predict(*pair)
            runs[precision]["total"].append(time.perf_counter() - t0)
            runs[precision]["adapt"].append(t2 - t1)
            runs[precision]["last"] = adapted
    for precision, r in runs.items():
        a = r["last"].adapted
        epe = epe_after(r["last"])
        print(f"\n{precision}: network size {a['network_size'][1]}x{a['network_size'][0]}; objective "
              f"{a['objective_first']:.3f} -> {a['objective_last']:.3f}"
              + (f"; EPE on the pair after adaptation {epe:.3f} px" if epe is not None else ""))
        print(f"adaptation: {np.median(r['adapt']):.1f} s (median of 3; {', '.join(f'{t:.1f}' for t in r['adapt'])})")
        print(f"load + adaptation + inference: {np.median(r['total']):.1f} s (target <= 60 s)")
    print(f"\nbfloat16 / float32 adaptation time: "
          f"{np.median(runs['bfloat16']['adapt']) / np.median(runs['float32']['adapt']):.2f}")


if __name__ == "__main__":
    main()
