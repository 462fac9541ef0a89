"""The paper's ablation (Tables I-II, the effect of the two geometric losses) at CPU scale.

Trains, with the same budget, data and seeds:
  1. baseline   -- UFlow: census + smoothness + self-supervision (a3 = a4 = 0)
  2. +ni        -- + non-intersection (a3 = 0.01)
  3. +nb        -- + non-blocking (a4 = 0.01)
  4. nccflow    -- + both (the paper)
  5. released   -- both, with the released-code non-intersection penalty
on the built-in synthetic data, evaluates every run on a held-out synthetic test split (another seed) and on the
real samples in ../shared/data/samples, counts the crossings and blocked pixels of each final model, and writes
runs/ablation/summary.md (the tables of docs/results.md) and docs/ablation.png.

    python experiments/ablation.py --steps 1500 --seeds 0 1 2 --workers 1 --threads 1 --val-every 150
                                                # the run in docs/results.md (about 3 CPU hours)
    python experiments/ablation.py --steps 50 --seeds 0 --variants baseline nccflow --out /tmp/abl   # a smoke run

The budget is fixed before looking at results; the script reports whatever it measures.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from paths import SAMPLES  # noqa: E402  (shared with the tests)

VARIANTS = {
    "baseline": {"loss.non_intersection": 0.0, "loss.non_blocking": 0.0},
    "+ni": {"loss.non_intersection": 0.01, "loss.non_blocking": 0.0},
    "+nb": {"loss.non_intersection": 0.0, "loss.non_blocking": 0.01},
    "nccflow": {"loss.non_intersection": 0.01, "loss.non_blocking": 0.01},
    "released": {"loss.non_intersection": 0.01, "loss.non_blocking": 0.01, "loss.penalty": "released"},
}
# The evaluation splits: validation during training, test after it; training uses seed 0 (the preset).
VAL_PAIRS, VAL_SEED, TEST_SEED = 32, 1000, 2000
ROOT = Path(__file__).resolve().parents[1]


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
    from nccflow.data import SyntheticFlow, from_spec
    from nccflow.evaluation.evaluate import evaluate
    from nccflow.inference.estimator import Estimator
    from nccflow.models.checkpoint import load_checkpoint, model_from_checkpoint
    from nccflow.training.config import load_config
    from nccflow.training.trainer import find_latest_checkpoint, train
    out = Path(args.out) / "runs" / variant / f"seed{seed}"
    overrides = [f"{k}={v}" for k, v in VARIANTS[variant].items()] + [
        f"optim.steps={args.steps}", f"seed={seed}", f"out_dir={out}", f"val_every={args.val_every}",
        f"data.val=synthetic:{VAL_PAIRS}:{VAL_SEED}", f"data.val_max_samples={VAL_PAIRS}", "checkpoint_every=0", "tensorboard=false",
        f"data.workers={args.workers}",
    ]
    cfg = load_config("synthetic", overrides=overrides)
    t0 = time.perf_counter()
    # An interrupted run of this variant and seed continues where it stopped (the folder holds its checkpoints).
    result = train(cfg, progress=False, resume=find_latest_checkpoint(out) is not None)
    minutes = (time.perf_counter() - t0) / 60
    model = model_from_checkpoint(load_checkpoint(result.last_checkpoint), result.last_checkpoint)
    est = Estimator(model, device="cpu")
    size = tuple(cfg.data.synthetic["size"])
    test = SyntheticFlow(args.test_pairs, seed=TEST_SEED, size=size)
    metrics = {"synthetic test": evaluate(est, test, progress=False)["image"]}
    for name, spec in real_sample_specs().items():
        metrics[name] = evaluate(est, from_spec(spec), progress=False)["image"]
    curve = [(r["step"], next(iter(r["val"].values()))["epe"]) for r in result.history if "val" in r]
    return {"variant": variant, "seed": seed, "steps": args.steps, "minutes": minutes, "metrics": metrics,
            "curve": curve}


def zero_flow_metrics(size: tuple[int, int], test_pairs: int) -> dict[str, dict]:
    """EPE/Fl of zero flow on every evaluation set of the ablation (the floor any trained run must beat)."""
    from nccflow.data import SyntheticFlow, from_spec
    from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator

    zero = zero_flow_estimator()
    sets = {"synthetic validation": SyntheticFlow(VAL_PAIRS, seed=VAL_SEED, size=size),
            "synthetic test": SyntheticFlow(test_pairs, seed=TEST_SEED, size=size)}
    sets.update({name: from_spec(spec) for name, spec in real_sample_specs().items()})
    return {name: evaluate(zero, ds, progress=False)["image"] for name, ds in sets.items()}


def _std(x: np.ndarray) -> float:
    return float(x.std(ddof=1)) if len(x) > 1 else 0.0


def summarise(records: list[dict], zero: dict[str, dict]) -> str:
    """Markdown: the table (mean ± std over seeds), the unpaired verdicts and the paired (same-seed) differences.

    A difference "exceeds the seed spread" when it is larger than twice the larger of the two seed standard
    deviations and the seed ranges do not overlap. The paired view uses that every variant of one seed starts from
    the same initial weights and sees the same batches: the per-seed difference to the baseline removes the
    seed-to-seed variation the variants share; it is called consistent when all seeds agree in sign and the mean
    is more than twice the standard deviation of the differences.
    """
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in records)]
    datasets = list(records[0]["metrics"])
    lines = ["| variant | seeds | " + " | ".join(f"{d} EPE | {d} Fl %" for d in datasets) + " |",
             "|---|---|" + "---|---|" * len(datasets)]
    lines.append("| zero flow | - | " + " | ".join(
        f"{zero[d]['epe']:.3f} | {zero[d]['flall']:.1f}" if d in zero else "- | -" for d in datasets) + " |")
    epe: dict = {}
    for v in variants:
        runs = sorted((r for r in records if r["variant"] == v), key=lambda r: r["seed"])
        cells = []
        for d in datasets:
            e = np.array([r["metrics"][d]["epe"] for r in runs])
            fl = np.array([r["metrics"][d]["flall"] for r in runs])
            epe[(v, d)] = {r["seed"]: r["metrics"][d]["epe"] for r in runs}
            cells += [f"{e.mean():.3f} ± {_std(e):.3f}", f"{fl.mean():.1f} ± {_std(fl):.1f}"]
        lines.append(f"| {v} | {len(runs)} | " + " | ".join(cells) + " |")
    verdicts, paired = [], []
    paired_lines = ["| variant - baseline | " + " | ".join(f"{d} ΔEPE" for d in datasets) + " |",
                    "|---|" + "---|" * len(datasets)]
    for v in variants:
        if v == "baseline" or ("baseline", datasets[0]) not in epe:
            continue
        cells = []
        for d in datasets:
            b = np.array(list(epe[("baseline", d)].values()))
            x = np.array(list(epe[(v, d)].values()))
            diff = x.mean() - b.mean()
            spread = max(_std(b), _std(x))
            separated = bool(x.max() < b.min() or x.min() > b.max())
            word = "exceeds" if abs(diff) > 2 * spread and separated else "does not exceed"
            verdicts.append(f"- {d}: {v} {'lowers' if diff < 0 else 'raises'} the mean EPE by {abs(diff):.3f} px vs "
                            f"the baseline, which {word} the seed spread (std {spread:.3f}; ranges "
                            f"{'do not overlap' if separated else 'overlap'}).")
            seeds = sorted(set(epe[(v, d)]) & set(epe[("baseline", d)]))
            dd = np.array([epe[(v, d)][s] - epe[("baseline", d)][s] for s in seeds])
            consistent = len(dd) > 1 and (np.all(dd < 0) or np.all(dd > 0)) and abs(dd.mean()) > 2 * _std(dd)
            cells.append(f"{dd.mean():+.3f} ± {_std(dd):.3f}{' (consistent)' if consistent else ''}")
            if consistent:
                paired.append(f"{v} on {d}")
        paired_lines.append(f"| {v} | " + " | ".join(cells) + " |")
    text = "\n".join(lines) + "\n\nUnpaired (mean over seeds against mean over seeds):\n\n" + "\n".join(verdicts)
    text += ("\n\nPaired (same seed: same initial weights and batches), EPE difference to the baseline, mean ± std "
             "over seeds (negative: the variant is better):\n\n" + "\n".join(paired_lines))
    text += "\n\nConsistent paired differences: " + (", ".join(paired) if paired else "none") + ".\n"
    return text


def plot(records: list[dict], zero: dict[str, dict], out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = dict(zip(VARIANTS, ("tab:gray", "tab:blue", "tab:green", "tab:red", "tab:purple")))
    z = zero["synthetic validation"]["epe"]  # the flow heads start at zero, so every curve starts at zero flow
    for v in VARIANTS:
        runs = [r for r in records if r["variant"] == v and r["curve"]]
        for r in runs:
            steps, epe = zip(*([(0, z)] + [tuple(p) for p in r["curve"]]))
            ax1.plot(steps, epe, color=colours[v], alpha=0.3, linewidth=0.8)
        if runs and all(len(r["curve"]) == len(runs[0]["curve"]) for r in runs):
            steps = [0] + [p[0] for p in runs[0]["curve"]]
            mean = [z] + list(np.mean([[p[1] for p in r["curve"]] for r in runs], axis=0))
            style = {"+nb": "--", "released": ":"}.get(v, "-")  # +nb and the baseline nearly coincide
            ax1.plot(steps, mean, color=colours[v], linewidth=2, linestyle=style, label=f"{v} (mean of {len(runs)})")
    ax1.axhline(zero["synthetic validation"]["epe"], color="black", linestyle="--", linewidth=1, label="zero flow")
    ax1.set_xlabel("training step")
    ax1.set_ylabel("EPE on held-out synthetic validation (px)")
    ax1.set_title("learning curves (thin: one seed; thick: mean)")
    ax1.legend()
    variants = [v for v in VARIANTS if any(r["variant"] == v for r in records)]
    means = [np.mean([r["metrics"]["synthetic test"]["epe"] for r in records if r["variant"] == v]) for v in variants]
    stds = [_std(np.array([r["metrics"]["synthetic test"]["epe"] for r in records if r["variant"] == v]))
            for v in variants]
    ax2.bar(variants, means, yerr=stds, color=[colours[v] for v in variants], capsize=4)
    for i, v in enumerate(variants):
        pts = [r["metrics"]["synthetic test"]["epe"] for r in records if r["variant"] == v]
        ax2.scatter([i] * len(pts), pts, color="black", s=10, zorder=3)
    ax2.axhline(zero["synthetic test"]["epe"], color="black", linestyle="--", linewidth=1, label="zero flow")
    ax2.legend(loc="lower right")
    ax2.set_ylabel("EPE on the synthetic test split (px)")
    ax2.set_title("final EPE, mean ± std over seeds (dots: seeds)")
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)


def geometry_table(records: list[dict], out: Path, size: tuple[int, int], test_pairs: int) -> str:
    """Markdown: how many crossing pairs and blocked pixels (:func:`nccflow.losses.geometry_violations`) the final
    forward flows of each variant have per test image, on the pixels the ground truth marks visible, next to the
    ground-truth flow itself. Per-run counts are cached in ``out/geometry.json``."""
    from nccflow.data import SyntheticFlow
    from nccflow.inference.estimator import Estimator
    from nccflow.losses import geometry_violations
    from nccflow.models.checkpoint import load_checkpoint, model_from_checkpoint

    cache_file = out / "geometry.json"
    split = {"pairs": test_pairs, "seed": TEST_SEED, "size": list(size)}
    cache = json.loads(cache_file.read_text()) if cache_file.exists() else {}
    if cache.get("split") != split:  # counts of another test split are not reused
        cache = {"split": split}
    test = SyntheticFlow(test_pairs, seed=TEST_SEED, size=size)
    samples = [test[i] for i in range(len(test))]

    def counts(flows: list) -> dict[str, float]:
        per = [geometry_violations(f, (~s["occ"]).float()[None, None]) for f, s in zip(flows, samples)]
        return {k: float(np.mean([p[k].item() for p in per])) for k in ("crossings", "blocked")}

    if "ground truth" not in cache:
        cache["ground truth"] = counts([s["flow"][None] for s in samples])
    for r in records:
        key = f"{r['variant']}/seed{r['seed']}/{r['steps']}"
        ckpt = out / "runs" / r["variant"] / f"seed{r['seed']}" / "checkpoints" / f"step_{r['steps']:08d}.pt"
        if key in cache or not ckpt.exists():
            continue
        est = Estimator(model_from_checkpoint(load_checkpoint(ckpt), ckpt), device="cpu")
        cache[key] = counts([est.predict_batch(s["images"][0:1], s["images"][1:2]).flow for s in samples])
    cache_file.write_text(json.dumps(cache, indent=1))
    gt = cache["ground truth"]
    lines = ["| flow | crossing pairs per image | blocked pixels per image |", "|---|---|---|",
             f"| ground truth | {gt['crossings']:.1f} | {gt['blocked']:.1f} |"]
    for v in VARIANTS:
        keys = [f"{r['variant']}/seed{r['seed']}/{r['steps']}" for r in records if r["variant"] == v]
        keys = [k for k in keys if k in cache]
        if not keys:
            continue
        cells = []
        for name in ("crossings", "blocked"):
            x = np.array([cache[k][name] for k in keys])
            cells.append(f"{x.mean():.1f} ± {_std(x):.1f}")
        lines.append(f"| {v} ({len(keys)} seeds) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def load_records(path: Path, steps: int) -> list[dict]:
    """The finished runs in ``path`` (JSON lines) trained for ``steps`` steps; runs of other budgets stay in the
    file but are left out, so that one file can hold several budgets and a rerun resumes only its own."""
    if not path.exists():
        return []
    records = []
    for number, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            r = json.loads(line)
        except json.JSONDecodeError as exc:
            raise SystemExit(f"{path}:{number}: not a JSON record ({exc}); remove the line to resume") from None
        if r.get("steps") == steps:
            records.append(r)
    return records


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
    records = load_records(records_file, args.steps)
    done = {(r["variant"], r["seed"]) for r in records}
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
    from nccflow.training.config import load_config

    size = tuple(load_config("synthetic").data.synthetic["size"])
    zero = zero_flow_metrics(size, args.test_pairs)
    table = summarise(records, zero)
    table += ("\nGeometry of the final forward flows on the synthetic test split (pixels visible in the ground truth; "
              "mean ± std over seeds):\n\n" + geometry_table(records, out, size, args.test_pairs) + "\n")
    plot(records, zero, Path(args.docs) / "ablation.png")
    minutes = sum(r["minutes"] for r in records)
    (out / "summary.md").write_text(table + f"\n\nTotal training time {minutes:.0f} min on {os.cpu_count()} CPU cores.\n")
    print(table)
    print(f"total training time {minutes:.1f} min; wrote {out / 'summary.md'} and {Path(args.docs) / 'ablation.png'}")


if __name__ == "__main__":
    main()
