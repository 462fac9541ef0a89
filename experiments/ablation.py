"""The paper's ablation (Tables I-II, the effect of the two geometric losses) at CPU scale.

Trains, with the same budget, data and seeds:
  1. baseline   -- UFlow: census + smoothness + self-supervision (a3 = a4 = 0)
  2. +ni        -- + non-intersection (a3 = 0.01)
  3. +nb        -- + non-blocking (a4 = 0.01)
  4. nccflow    -- + both (the paper)
  5. released   -- both, with the released-code non-intersection penalty
on the built-in synthetic data, evaluates every run on a held-out synthetic test split (another seed) and on the
real samples in ../shared/data/samples, and writes docs/results.md and docs/ablation.png.

    python experiments/ablation.py --steps 1500 --seeds 0 1 2            # the run reported in docs/results.md
    python experiments/ablation.py --steps 50 --seeds 0 --variants baseline nccflow --out /tmp/abl   # a smoke run

The budget is fixed before looking at results; the script reports whatever it measures.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

VARIANTS = {
    "baseline": {"loss.non_intersection": 0.0, "loss.non_blocking": 0.0},
    "+ni": {"loss.non_intersection": 0.01, "loss.non_blocking": 0.0},
    "+nb": {"loss.non_intersection": 0.0, "loss.non_blocking": 0.01},
    "nccflow": {"loss.non_intersection": 0.01, "loss.non_blocking": 0.01},
    "released": {"loss.non_intersection": 0.01, "loss.non_blocking": 0.01, "loss.penalty": "released"},
}
ROOT = Path(__file__).resolve().parents[1]
SAMPLES = ROOT.parent / "shared" / "data" / "samples"


def real_sample_specs() -> dict[str, str]:
    if not SAMPLES.is_dir():
        return {}
    return {
        "chairs (3 real pairs)": f"chairs:{SAMPLES}/FlyingChairs_release:all",
        "sintel clean (1 pair)": f"sintel-clean:{SAMPLES}/Sintel:training",
        "sintel final (1 pair)": f"sintel-final:{SAMPLES}/Sintel:training",
        "kitti 2015 (1 pair)": f"kitti2015:{SAMPLES}/KITTI2015:training",
    }


def run_one(variant: str, seed: int, args) -> dict:
    from nccflow.checkpoint import load_checkpoint, model_from_checkpoint
    from nccflow.config import load_config
    from nccflow.data import SyntheticFlow, from_spec
    from nccflow.estimator import Estimator
    from nccflow.evaluate import evaluate
    from nccflow.train import train

    out = Path(args.out) / "runs" / variant / f"seed{seed}"
    overrides = [f"{k}={v}" for k, v in VARIANTS[variant].items()] + [
        f"optim.steps={args.steps}", f"seed={seed}", f"out_dir={out}", f"val_every={args.val_every}",
        "data.val=synthetic:32:1000", "data.val_max_samples=32", "checkpoint_every=0", "tensorboard=false",
        f"data.workers={args.workers}",
    ]
    cfg = load_config("synthetic", overrides=overrides)
    t0 = time.perf_counter()
    result = train(cfg, progress=False)
    minutes = (time.perf_counter() - t0) / 60
    model = model_from_checkpoint(load_checkpoint(result.last_checkpoint), result.last_checkpoint)
    est = Estimator(model, device="cpu")
    size = tuple(cfg.data.synthetic["size"])
    test = SyntheticFlow(args.test_pairs, seed=2000, size=size)
    metrics = {"synthetic test": evaluate(est, test, progress=False)["image"]}
    for name, spec in real_sample_specs().items():
        metrics[name] = evaluate(est, from_spec(spec), progress=False)["image"]
    curve = [(r["step"], r["val_epe"]) for r in result.history if "val_epe" in r]
    return {"variant": variant, "seed": seed, "minutes": minutes, "metrics": metrics, "curve": curve}


def summarise(records: list[dict], out_dir: Path, args) -> str:
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in records)]
    datasets = list(records[0]["metrics"])
    lines = ["| variant | " + " | ".join(f"{d} EPE | {d} Fl %" for d in datasets) + " |",
             "|---|" + "---|---|" * len(datasets)]
    stats: dict = {}
    for v in variants:
        runs = [r for r in records if r["variant"] == v]
        cells = []
        for d in datasets:
            epe = np.array([r["metrics"][d]["epe"] for r in runs])
            fl = np.array([r["metrics"][d]["flall"] for r in runs])
            stats[(v, d)] = (epe.mean(), epe.std(ddof=1) if len(epe) > 1 else 0.0, epe)
            cells += [f"{epe.mean():.3f} ± {stats[(v, d)][1]:.3f}", f"{fl.mean():.1f} ± {fl.std(ddof=1) if len(fl) > 1 else 0:.1f}"]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    verdicts = []
    for d in datasets:
        if ("baseline", d) not in stats:
            continue
        b_mean, b_std, b_all = stats[("baseline", d)]
        for v in variants:
            if v == "baseline":
                continue
            m, s, all_v = stats[(v, d)]
            diff = m - b_mean
            spread = max(b_std, s)
            separated = (all_v.max() < b_all.min()) or (all_v.min() > b_all.max())
            word = "exceeds" if abs(diff) > 2 * spread and separated else "does not exceed"
            verdicts.append(f"- {d}: {v} {'lowers' if diff < 0 else 'raises'} the mean EPE by {abs(diff):.3f} px vs the "
                            f"baseline, which {word} the seed spread (std {spread:.3f}; ranges "
                            f"{'do not overlap' if separated else 'overlap'}).")
    return "\n".join(lines) + "\n\n" + "\n".join(verdicts)


def plot(records: list[dict], out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = dict(zip(VARIANTS, ("tab:gray", "tab:blue", "tab:green", "tab:red", "tab:purple")))
    for r in records:
        if r["curve"]:
            steps, epe = zip(*r["curve"])
            ax1.plot(steps, epe, color=colours[r["variant"]], alpha=0.7,
                     label=r["variant"] if r["seed"] == min(x["seed"] for x in records) else None)
    ax1.set_xlabel("training step")
    ax1.set_ylabel("EPE on held-out synthetic validation (px)")
    ax1.set_title("learning curves (one line per seed)")
    ax1.legend()
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in records)]
    means = [np.mean([r["metrics"]["synthetic test"]["epe"] for r in records if r["variant"] == v]) for v in variants]
    stds = [np.std([r["metrics"]["synthetic test"]["epe"] for r in records if r["variant"] == v]) for v in variants]
    ax2.bar(variants, means, yerr=stds, color=[colours[v] for v in variants], capsize=4)
    for i, v in enumerate(variants):
        pts = [r["metrics"]["synthetic test"]["epe"] for r in records if r["variant"] == v]
        ax2.scatter([i] * len(pts), pts, color="black", s=10, zorder=3)
    ax2.set_ylabel("EPE on the synthetic test split (px)")
    ax2.set_title("final EPE, mean ± std over seeds (dots: seeds)")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1500)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=list(VARIANTS))
    parser.add_argument("--val-every", type=int, default=250)
    parser.add_argument("--test-pairs", type=int, default=64)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: leave the default)")
    parser.add_argument("--out", default=str(ROOT / "runs" / "ablation"))
    parser.add_argument("--docs", default=str(ROOT / "docs"))
    args = parser.parse_args()
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    records_file = out / "records.jsonl"
    done = set()
    records = []
    if records_file.exists():  # resumable: finished runs are not repeated
        for line in records_file.read_text().splitlines():
            r = json.loads(line)
            records.append(r)
            done.add((r["variant"], r["seed"]))
    for seed in args.seeds:
        for variant in args.variants:
            if (variant, seed) in done:
                continue
            print(f"training {variant} seed {seed} for {args.steps} steps", flush=True)
            r = run_one(variant, seed, args)
            print(f"  {r['minutes']:.1f} min, synthetic test EPE {r['metrics']['synthetic test']['epe']:.3f}", flush=True)
            records.append(r)
            with open(records_file, "a") as f:
                f.write(json.dumps(r, default=float) + "\n")
    records = [r for r in records if r["variant"] in args.variants and r["seed"] in args.seeds]
    table = summarise(records, out, args)
    plot(records, Path(args.docs) / "ablation.png")
    minutes = sum(r["minutes"] for r in records)
    (out / "summary.md").write_text(table + f"\n\nTotal training time {minutes:.0f} min on {os.cpu_count()} CPU cores.\n")
    print(table)
    print(f"total training time {minutes:.1f} min; wrote {out / 'summary.md'} and {Path(args.docs) / 'ablation.png'}")


if __name__ == "__main__":
    main()
