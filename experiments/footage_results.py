"""Numbers of the real-footage models (issue 13), each part written to ``docs/footage-results/PART.json``:

    python experiments/footage_results.py [--part maxside|samples|adapt|synthetic|heldout|all]

- ``training``: minutes of training steps of the two recipe runs, from their committed metrics logs.
- ``maxside``: the inference size of ``footage-cpu`` chosen without labels: the mean census figure on the
  held-out permissive clips for each candidate longer side (the smallest wins).
- ``samples``: per-image EPE / Fl on the real samples of ../shared/data/samples at native resolution, per
  group, for the models (at their recommended inference options), zero flow, Farneback, DIS fast, DIS medium.
- ``adapt``: the same for ``footage-cpu`` adapted on each pair with the default budget (:class:`nccflow.inference.adapt.AdaptConfig`), with the seconds each adaptation took.
- ``synthetic``: the built-in synthetic test split (64 pairs, seed 2000, 96x128).
- ``heldout``: label-free figures (:mod:`nccflow.evaluation.labelfree`: census, photometric error, forward-backward
  consistency, occlusion fraction, geometry violations) on clips the models never saw: the held-out
  permissive clips and the noncommercial ones (up to 4 pairs each, spread over the clip).

Each part replaces its own file and leaves the others (parts can run side by side, one thread each);
``docs/footage-results.md`` is then rewritten from all the files there. Needs ``opencv-python-headless`` (``baselines`` extra) and PyAV.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Subset

from nccflow import load_estimator
from nccflow.data import SyntheticFlow, from_spec
from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator
from nccflow.evaluation.labelfree import LABEL_FREE_KEYS
from nccflow.inference.adapt import AdaptConfig

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_card import OpenCVFlow  # noqa: E402
from paths import FOOTAGE, ROOT, SAMPLE_GROUPS, SAMPLES  # noqa: E402
from train_footage_model import HELD_OUT  # noqa: E402

OUT = ROOT / "docs" / "footage-results"
TABLES = ROOT / "docs" / "footage-results.md"
BASELINE = ROOT / "runs" / "footage-uflow" / "footage-uflow.pt"
MAX_SIDES = (None, 1024, 768, 640, 512, 384)
PAIRS_PER_CLIP = 4


def held_out_clips() -> dict[str, str]:
    clips = {f"{name} (permissive, held out)": spec.format(FOOTAGE / "permissive") for name, spec in HELD_OUT.items()}
    for path in sorted((FOOTAGE / "noncommercial").iterdir()):
        kind = "frames" if path.is_dir() else "video"
        clips[f"{path.stem} (noncommercial)"] = f"{kind}:{path}"
    return clips


def spread(dataset, count: int = PAIRS_PER_CLIP):
    return Subset(dataset, sorted({int(i) for i in np.linspace(0, len(dataset) - 1, min(count, len(dataset)))}))


def models() -> dict:
    found = {"nccflow footage-cpu": load_estimator("footage-cpu", device="cpu"),
             "nccflow synthetic-cpu": load_estimator("synthetic-cpu", device="cpu")}
    if BASELINE.is_file():
        found["UFlow baseline (a3 = a4 = 0)"] = load_estimator(BASELINE, device="cpu")
    return found


def classical() -> dict:
    return {"zero flow": zero_flow_estimator(), "Farneback": OpenCVFlow("farneback"), "DIS fast": OpenCVFlow("dis-fast"),
            "DIS medium": OpenCVFlow("dis-medium")}


def _epe(result: dict) -> dict:
    return {"epe": result["image"]["epe"], "flall": result["image"]["flall"], "pairs": result["count"]}


def part_maxside() -> dict:
    rows = {}
    clips = {name: spread(from_spec(spec)) for name, spec in held_out_clips().items() if "permissive" in name}
    for side in MAX_SIDES:
        est = load_estimator("footage-cpu", device="cpu", max_side=side)
        per_clip = {name: evaluate(est, ds, progress=False)["label_free"] for name, ds in clips.items()}
        rows[str(side)] = {"census": float(np.mean([r["census"] for r in per_clip.values()])), "clips": per_clip}
        print(f"max_side {side}: mean census {rows[str(side)]['census']:.4f}", flush=True)
    best = min(rows, key=lambda k: rows[k]["census"])
    return {"candidates": rows, "chosen": best}


def _groups() -> dict:
    return {name: from_spec(spec.format(SAMPLES)) for name, spec in SAMPLE_GROUPS.items()}


def part_samples() -> dict:
    groups = _groups()
    table = {}
    for name, method in {**models(), **classical()}.items():
        table[name] = {g: _epe(evaluate(method, ds, progress=False)) for g, ds in groups.items()}
        print(name, {g: round(v["epe"], 3) for g, v in table[name].items()}, flush=True)
    return table


def part_adapt() -> dict:
    groups = _groups()
    table = {}
    for name, est in models().items():
        if name != "nccflow footage-cpu":  # the shipped default is the model a user adapts
            continue
        rows = {}
        for g, ds in groups.items():
            epes, fls, seconds = [], [], []
            for i in range(len(ds)):  # each pair is its own clip
                t0 = time.perf_counter()
                adapted = est.adapt(Subset(ds, [i]), progress=False)
                seconds.append(time.perf_counter() - t0)
                r = evaluate(adapted, Subset(ds, [i]), progress=False)["image"]
                epes.append(r["epe"])
                fls.append(r["flall"])
            rows[g] = {"epe": float(np.mean(epes)), "flall": float(np.mean(fls)), "pairs": len(ds),
                       "seconds": seconds, "frame_size": list(ds[0]["images"].shape[-2:])}
        table[f"{name} + adapt ({AdaptConfig().steps} steps)"] = rows
        print(name, {g: (round(v["epe"], 3), [round(s, 1) for s in v["seconds"]]) for g, v in rows.items()}, flush=True)
    return table


def part_synthetic() -> dict:
    test = SyntheticFlow(64, seed=2000, size=(96, 128))
    return {name: _epe(evaluate(m, test, progress=False)) for name, m in {**models(), **classical()}.items()}


def part_heldout() -> dict:
    methods = {**models(), "Farneback": OpenCVFlow("farneback"), "DIS medium": OpenCVFlow("dis-medium")}
    table = {}
    for clip, spec in held_out_clips().items():
        ds = spread(from_spec(spec))
        rows = {name: evaluate(m, ds, progress=False)["label_free"] for name, m in methods.items()}
        table[clip] = {"pairs": len(ds), "methods": rows}
        print(clip, {k: round(v["census"], 3) for k, v in rows.items()}, flush=True)
    return table


def part_training() -> dict:
    """Minutes of training steps of the two recipe runs: the sum of the logged steps / steps_per_s over the
    metrics logs copied beside the results (``train-footage-*.metrics.jsonl``); validation not included."""
    out = {}
    for name in ("footage-cpu", "footage-uflow"):
        rows = [json.loads(line) for line in (OUT / f"train-{name}.metrics.jsonl").read_text().splitlines()
                if '"steps_per_s"' in line]
        seconds, previous = 0.0, 0
        for row in rows:
            seconds += (row["step"] - previous) / row["steps_per_s"]
            previous = row["step"]
        out[name] = {"steps": previous, "minutes": seconds / 60}
        print(name, f"{seconds / 60:.1f} min of steps", flush=True)
    return out


PARTS = {"training": part_training, "maxside": part_maxside, "samples": part_samples, "adapt": part_adapt, "synthetic": part_synthetic,
         "heldout": part_heldout}


def write_tables(data: dict) -> None:
    lines = ["# Real-footage results", "", "Written by `experiments/footage_results.py` from `footage-results/*.json` "
             "(the numbers as the script printed them); per part, the machine and threads it ran on:", ""]
    lines += [f"- {part}: {entry['machine']}, {entry['seconds']:.0f} s" for part, entry in data.items()] + [""]
    data = {part: entry["result"] for part, entry in data.items()}
    if "training" in data:
        lines += ["## Training time (steps only, from the runs' logged steps per second)", ""]
        lines += [f"- {k}: {v['steps']} steps, {v['minutes']:.0f} min" for k, v in data["training"].items()] + [""]
    if "maxside" in data:
        lines += ["## Inference size chosen without labels (held-out permissive clips, mean census)", "",
                  "| max_side | census |", "|---|---|"]
        lines += [f"| {k} | {v['census']:.4f} |" for k, v in data["maxside"]["candidates"].items()]
        lines += ["", f"Chosen: {data['maxside']['chosen']}.", ""]
    for part, title in (("samples", "Real samples, native resolution: per-image EPE / Fl-all %"),
                        ("adapt", "Real samples after adaptation on each pair: EPE / Fl-all % (seconds per pair)")):
        if part not in data:
            continue
        groups = list(next(iter(data[part].values())))
        lines += [f"## {title}", "", "| method | " + " | ".join(groups) + " |", "|---|" + "---|" * len(groups)]
        for name, row in data[part].items():
            cells = [f"{row[g]['epe']:.2f} / {row[g]['flall']:.1f}" + (
                f" ({', '.join(f'{s:.0f}' for s in row[g]['seconds'])} s)" if "seconds" in row[g] else "")
                for g in groups]
            lines.append(f"| {name} | " + " | ".join(cells) + " |")
        lines.append("")
    if "synthetic" in data:
        lines += ["## Synthetic test split (64 pairs, seed 2000, 96x128)", "", "| method | EPE | Fl-all % |",
                  "|---|---|---|"]
        lines += [f"| {k} | {v['epe']:.2f} | {v['flall']:.1f} |" for k, v in data["synthetic"].items()]
        lines.append("")
    if "heldout" in data:
        lines += ["## Held-out clips, label-free (lower is better but for occluded; crossings / blocked per 1000 "
                  "visible pixels)", ""]
        methods = list(next(iter(data["heldout"].values()))["methods"])
        lines += [f"**Mean over the {len(data['heldout'])} clips**", "", "| method | " + " | ".join(LABEL_FREE_KEYS) + " |",
                  "|---|" + "---|" * len(LABEL_FREE_KEYS)]
        for name in methods:
            means = [np.mean([e["methods"][name][k] for e in data["heldout"].values()]) for k in LABEL_FREE_KEYS]
            lines.append(f"| {name} | " + " | ".join(f"{m:.3f}" for m in means) + " |")
        lines.append("")
        for clip, entry in data["heldout"].items():
            lines += [f"**{clip}** ({entry['pairs']} pairs)", "", "| method | " + " | ".join(LABEL_FREE_KEYS) + " |",
                      "|---|" + "---|" * len(LABEL_FREE_KEYS)]
            lines += [f"| {name} | " + " | ".join(f"{row[k]:.3f}" for k in LABEL_FREE_KEYS) + " |"
                      for name, row in entry["methods"].items()]
            lines.append("")
    TABLES.write_text("\n".join(lines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--part", choices=[*PARTS, "all"], default="all")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    OUT.mkdir(parents=True, exist_ok=True)
    machine = (f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch thread(s), torch "
               f"{torch.__version__}")
    for name in PARTS if args.part == "all" else [args.part]:
        t0 = time.perf_counter()
        result = PARTS[name]()
        entry = {"machine": machine, "seconds": time.perf_counter() - t0, "result": result}
        (OUT / f"{name}.json").write_text(json.dumps(entry, indent=1))
        print(f"{name}: {entry['seconds']:.0f} s; wrote {OUT / f'{name}.json'}", flush=True)
    write_tables({p: json.loads((OUT / f"{p}.json").read_text()) for p in PARTS if (OUT / f"{p}.json").is_file()})
    print(f"wrote {TABLES}")


if __name__ == "__main__":
    main()
