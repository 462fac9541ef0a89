"""How hard each term pulls on the campaign's network: the norm of the weighted gradient of census (a1 = 1) and of
distill (its campaign weight) over all parameters of footage-cpu's network (the campaign's start), on one batch of 4
teacher pairs and one of 4 warped pairs, augmented as the campaign augments them (train mode, step 100, one thread).

    python experiments/distill_gradients.py > experiments/distill_gradients.txt
"""

from __future__ import annotations

import platform
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_distilled_model as campaign  # noqa: E402

from nccflow import load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.losses.objective import TERMS, UnsupervisedObjective  # noqa: E402
from nccflow.training.batches import AugmentedPairs  # noqa: E402
from nccflow.training.config import load_config  # noqa: E402


def main() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = load_config("footage", overrides=campaign.overrides(Path("unused")))
    parts = {"teacher": from_spec(f"teacher:{campaign.TEACHER}"),
             "warped": from_spec(f"warped:240:0:{campaign.clip_specs()[4]}")}
    net = load_estimator("footage-cpu").model.train()
    print(f"machine: {platform.machine()}, 1 thread, torch {torch.__version__}; distill weight {cfg.loss.distill}")
    for name, data in parts.items():
        pairs = AugmentedPairs(data, cfg.augment, targets=True)
        items = [pairs[(i * 37 % len(data), i)] for i in range(4)]
        batch = {k: torch.stack([it[k] for it in items]) for k in items[0]}
        targets = {"flow": batch["flow"], "valid": batch["valid"]}
        for term in ("census", "distill"):
            net.zero_grad()
            total, terms = UnsupervisedObjective(cfg.loss, terms=[TERMS[term]])(
                net, batch["images"][:, 0], batch["images"][:, 1], 100, targets=targets)
            total.backward()
            norm = torch.sqrt(sum((p.grad**2).sum() for p in net.parameters() if p.grad is not None))
            print(f"{name:8s} {term:8s} value {float(terms[term]):8.3f}   weighted gradient norm {float(norm):.3f}")


if __name__ == "__main__":
    main()
