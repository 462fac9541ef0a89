"""Wall time of the default adaptation (``Estimator.adapt`` / ``nccflow infer --adapt``) on a 1024x436 pair.

Loads the shipped ``footage-cpu`` model and adapts it with the default :class:`nccflow.adapt.AdaptConfig` on
the Sintel alley_1 sample pair (1024x436) of ../shared/data/samples, or on a random pair of that size where the
samples are absent; three runs, each from the shipped model, median reported, with the model load and the
first inference. Target: at most 60 s on the 2-core development machine. Run as ``python benchmarks/adapt.py``.
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

from nccflow import load_estimator
from nccflow.adapt import AdaptConfig
from nccflow.io import read_image

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
from paths import SAMPLES  # noqa: E402


def frames() -> tuple[list[np.ndarray], str]:
    scene = SAMPLES / "Sintel" / "training" / "clean" / "alley_1"
    if scene.is_dir():
        return [read_image(scene / "frame_0002.png"), read_image(scene / "frame_0003.png")], "Sintel clean alley_1 2-3"
    rng = np.random.default_rng(0)
    return [rng.integers(0, 256, (436, 1024, 3), dtype=np.uint8) for _ in range(2)], "random pair"


def main() -> None:
    pair, source = frames()
    config = AdaptConfig()
    print(f"machine: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, torch "
          f"{torch.__version__}")
    print(f"pair: {source}, {pair[0].shape[1]}x{pair[0].shape[0]}; default budget: {config.steps} steps")
    totals, adapts = [], []
    for _ in range(3):
        t0 = time.perf_counter()
        est = load_estimator("footage-cpu", device="cpu")
        t1 = time.perf_counter()
        adapted = est.adapt(pair, progress=False)
        t2 = time.perf_counter()
        adapted.predict(*pair)
        totals.append(time.perf_counter() - t0)
        adapts.append(t2 - t1)
    print(f"network size {adapted.adapted['network_size'][1]}x{adapted.adapted['network_size'][0]}; objective "
          f"{adapted.adapted['objective_first']:.3f} -> {adapted.adapted['objective_last']:.3f}")
    print(f"adaptation: {np.median(adapts):.1f} s (median of 3; {', '.join(f'{t:.1f}' for t in adapts)})")
    print(f"load + adaptation + inference: {np.median(totals):.1f} s (target <= 60 s)")


if __name__ == "__main__":
    main()
