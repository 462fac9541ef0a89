"""What running the two starts' chains as one batch (0.7.1, ``Estimator._chains``) changes in footage-cpu's
default against running each chain apart as 0.7.0 did: the chains themselves, the default's final flow, and its
EPE, on every real sample pair (native resolution) and on the benchmark's 448x1024 pair.

    python experiments/batched_chains.py > experiments/batched_chains.txt

``Apart`` is the default estimator with :attr:`~nccflow.Estimator.batches_chains` off (its answer equals 0.7.0's
default bit for bit; ``benchmarks/default_inference.py``'s ``As070`` checks that). Float32, this machine's threads.
"""

from __future__ import annotations

import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402
from real_motion import speed_pair  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402


class Apart(Estimator):
    """The estimator with each start's chain run on its own, a batch of one per pass."""

    @property
    def batches_chains(self) -> bool:
        return False


def epe(flow: torch.Tensor, item: dict) -> float:
    valid = item["valid"].bool().reshape(item["flow"].shape[-2:])
    return float((flow[0] - item["flow"]).norm(dim=0)[valid].mean())


@torch.no_grad()
def main() -> None:
    batched = load_estimator("footage-cpu", device="cpu", precision="float32")
    apart = Apart(batched.model, device="cpu", **batched.settings)
    print(f"# python experiments/batched_chains.py; {time.strftime('%Y-%m-%d %H:%M')}; {platform.machine()}, "
          f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print("# px; chains: max |batched - apart| over both chains; default: max and mean |batched - apart| of the "
          "final flow; EPE of each")
    print(f"{'pair':30s} {'chains max':>10s} {'default max':>11s} {'mean':>9s} {'EPE batched':>12s} {'apart':>10s}")
    pairs = [(f"{group} #{i}", data[i]) for group, spec in SAMPLE_GROUPS.items()
             for data in [from_spec(spec.format(SAMPLES))] for i in range(len(data))]
    x1, x2 = speed_pair()
    pairs.append(("sintel alley_1 at 448x1024", {"images": torch.cat([x1, x2])}))
    for name, item in pairs:
        a, b = item["images"][0:1], item["images"][1:2]
        chains = max(float((p - q).abs().max()) for p, q in zip(batched._chains(a, b), apart._chains(a, b)))
        f, g = batched.predict_batch(a, b).flow, apart.predict_batch(a, b).flow
        diff = (f - g).norm(dim=1)
        errors = f"{epe(f, item):12.5f} {epe(g, item):10.5f}" if "flow" in item else f"{'-':>12s} {'-':>10s}"
        print(f"{name:30s} {chains:10.2e} {float(diff.max()):11.2e} {float(diff.mean()):9.2e} {errors}", flush=True)


if __name__ == "__main__":
    main()
