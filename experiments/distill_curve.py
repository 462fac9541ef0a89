"""The learning curve of the ``footage-distill-cpu`` campaign: the network alone, measured at a checkpoint.

    python experiments/distill_curve.py [--checkpoint PATH] [--label TEXT]   # appends one line to the curve
    python experiments/distill_curve.py --table                              # the curve as a Markdown table
    python experiments/distill_curve.py --hours                              # training hours per round, in all

Runs the network alone (one pass at a longer side of 256, 384 and 512 px, float32, nothing classical, no refinement) of
the campaign's latest checkpoint (or ``--checkpoint``; ``footage-cpu`` gives the campaign's starting point) on every
part with ground truth of ``experiments/real_motion.py`` — the real samples (Chairs, Sintel clean / final, KITTI),
``synthetic-large``, ``footage-warped`` and ``synthetic-driving`` — and appends per-image mean EPE per group to
``experiments/distill_curve.jsonl`` (rewritten atomically) with the step, the training time so far (from the run's
``metrics.jsonl``) and the machine. DIS medium and DenseRLOF on the same pairs are the first line (``--baselines``).

Beside them, ``footage-strided`` (one pair of each held-out clip at strides 4 and 8, clips the campaign never trains
on, no ground truth): the label-free ``photo`` (mean |grey difference| 0-255 after warping, over the pixels the
method calls visible) and ``fb`` (forward-backward disagreement, px), averaged over the clips. ``census`` is left
out: the networks are trained on it.

With ``--hybrid``, the checkpoint's network also runs through the shipped default inference (``footage-cpu``'s
settings: the network chains, DIS and the homography as candidates, the choice, the refinement;
``real_motion.DEFAULT_LABEL``), and so does a network that predicts zero flow: what the network adds to the default
(issue 36's second goal), in the same run.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from large_motion import SyntheticDriving, WarpedFootage, footage_strided, synthetic_large  # noqa: E402
from model_card import OpenCVFlow  # noqa: E402
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402
from real_motion import _SHIPPED, ZeroFlowNetwork, machine  # noqa: E402
from train_distilled_model import CAMPAIGN, LATEST, ROUNDS  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.core.outputs import write_atomic  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.evaluation.evaluate import evaluate  # noqa: E402
from nccflow.models.checkpoint import load_checkpoint  # noqa: E402
from nccflow.training.trainer import find_latest_checkpoint  # noqa: E402

CURVE = Path(__file__).with_suffix(".jsonl")
SIDES = (256, 384, 512)
HYBRID = "default inference (footage-cpu's settings)"
HYBRID_ZERO = f"{HYBRID}, network replaced by zero flow"
NO_STEP = ("DIS medium", HYBRID_ZERO)  # rows that measure no checkpoint
LABEL_FREE = ("photo", "fb")


def groups() -> dict:
    out = {g: from_spec(s.format(SAMPLES)) for g, s in SAMPLE_GROUPS.items()}
    out["synthetic-large"] = synthetic_large(8)
    out["footage-warped"] = WarpedFootage(per_clip=2)
    out["synthetic-driving"] = SyntheticDriving(8)
    return out


def label_free(method, datasets: dict) -> dict:
    """{"footage-strided photo": mean over the held-out clip:stride datasets, "footage-strided fb": ...}."""
    rows = [evaluate(method, ds, progress=False)["label_free"] for ds in datasets.values()]
    return {f"footage-strided {k}": round(sum(r[k] for r in rows) / len(rows), 3) for k in LABEL_FREE}


def training_seconds(run: Path, step: int) -> float:
    """Seconds of training up to ``step``: the run's logged steps over their logged speed."""
    total, last = 0.0, 0
    path = run / "metrics.jsonl"
    if not path.is_file():
        return 0.0
    for line in path.read_text().splitlines():
        record = json.loads(line)
        if "steps_per_s" in record and record["step"] <= step:
            total += (record["step"] - last) / record["steps_per_s"]
            last = record["step"]
    return total


def campaign_seconds(run: Path, step: int) -> float:
    """Training seconds up to ``step`` of ``run``, plus those of the round it started from (a round whose
    ``init_from`` is another round's checkpoint ``step_N.pt`` continues that round's training up to step N; the
    step is read from the name, since an earlier round's checkpoint leaves git once the next one is committed)."""
    seconds = training_seconds(run, step)
    init = Path(ROUNDS[run.name].init_from) if run.name in ROUNDS else None
    found = re.fullmatch(r"step_(\d+)\.pt", init.name) if init is not None else None
    if found and init.parent.parent.parent == CAMPAIGN:
        seconds += campaign_seconds(init.parent.parent, int(found.group(1)))
    return seconds


def hours() -> str:
    """Each round's training hours up to its last logged step (its own steps only, :func:`training_seconds`) and the
    campaign's total: the "h of training in all" of ``docs/distillation.md`` (``campaign_hours.txt``)."""
    lines, total = [], 0.0
    for run in sorted(path.parent for path in CAMPAIGN.glob("*/metrics.jsonl")):
        last = max(json.loads(line).get("step", 0) for line in (run / "metrics.jsonl").read_text().splitlines() if line)
        seconds = training_seconds(run, last)
        total += seconds
        lines.append(f"{run.name:<32} step {last:6d}  {seconds / 3600:6.2f} h")
    return "\n".join([*lines, f"{'all rounds':<32} {'':11}  {total / 3600:6.2f} h"])


def table() -> str:
    """The curve as the Markdown table docs/distillation.md shows: one row per measurement, per-image mean EPE per
    group, with the per-pair geometric mean in brackets where it was measured, then the held-out label-free figures
    ("-" in the rows measured before they were added)."""
    records = [json.loads(line) for line in CURVE.read_text().splitlines() if line.strip()]
    names = list(records[0]["epe"])
    free = [k for k in dict.fromkeys(k for r in records for k in r.get("label_free", {}))]
    lines = [f"| method | step | training h | {' | '.join(names + free)} |",
             "|---|---|---|" + "---|" * (len(names) + len(free))]
    for r in records:
        step = "-" if r["method"] in NO_STEP or r["method"].startswith("DenseRLOF") else str(r["step"])
        hours = "-" if step == "-" else f"{r['training_hours']:.2f}"
        if step not in ("-", "0") and r.get("round", "footage-distill") != "footage-distill":  # 0: the start
            step = f"{r['round']} {step}"
        name = f"{r['method']} ({r['label']})" if r["label"] and step != "-" else r["method"]
        gm = r.get("epe_geomean", {})
        cells = " | ".join([f"{r['epe'][n]:.3f}" + (f" ({gm[n]:.3f})" if n in gm else "") if n in r["epe"] else "-"
                            for n in names]
                           + [f"{r['label_free'][k]:.3f}" if k in r.get("label_free", {}) else "-" for k in free])
        lines.append(f"| {name} | {step} | {hours} | {cells} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--round", choices=sorted(ROUNDS), default=LATEST, help=f"the run (default {LATEST})")
    parser.add_argument("--checkpoint", default=None, help="default: the round's latest checkpoint")
    parser.add_argument("--baselines", action="store_true", help="also measure DIS medium and DenseRLOF")
    parser.add_argument("--hybrid", action="store_true",
                        help="also the default inference with this network (with --baselines: and with a "
                             "zero-flow network)")
    parser.add_argument("--label", default="")
    parser.add_argument("--table", action="store_true", help="print the curve as a Markdown table and stop")
    parser.add_argument("--hours", action="store_true",
                        help="print each round's training hours (its own steps, from metrics.jsonl) and their sum, and stop")
    args = parser.parse_args()
    if args.table:
        print(table())
        return
    if args.hours:
        print(hours())
        return
    torch.set_num_threads(min(2, torch.get_num_threads()))
    run = CAMPAIGN / args.round
    source = args.checkpoint or str(find_latest_checkpoint(run))
    step = load_checkpoint(source)["step"] if Path(source).is_file() else 0
    data, held_out = groups(), footage_strided(pairs_per_clip=1)
    methods = {f"network alone, one pass at {s}": load_estimator(source, device="cpu", precision="float32", max_side=s,
                                                                 coarse_to_fine=(), starts=("zero",), classical=(),
                                                                 refine=False, colour_weight=0.0,
                                                                 homography_margins=(0.0, 0.0))
               for s in SIDES}
    if args.hybrid:
        network = methods[f"network alone, one pass at {SIDES[0]}"].model
        methods[HYBRID] = Estimator(network, device="cpu", precision="float32", **_SHIPPED)
        if args.baselines:  # it measures no checkpoint: a baseline of the default
            methods[HYBRID_ZERO] = Estimator(ZeroFlowNetwork(network.multiple), device="cpu", precision="float32",
                                             **_SHIPPED)
    if args.baselines:
        methods = {"DIS medium": OpenCVFlow("dis-medium"),
                   "DenseRLOF (OpenCV-contrib, default parameters)": OpenCVFlow("dense-rlof"), **methods}
    for name, method in methods.items():
        t0 = time.perf_counter()
        results = {g: evaluate(method, ds, progress=False)["image"] for g, ds in data.items()}
        row = {g: round(r["epe"], 3) for g, r in results.items()}
        geomean = {g: round(r["epe_geomean"], 3) for g, r in results.items()}
        record = {"method": name, "source": Path(source).name if Path(source).is_file() else source, "step": step,
                  "round": args.round, "training_hours": round(campaign_seconds(run, step) / 3600 if Path(source).is_file() else 0.0, 3),
                  "label": args.label,
                  "machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M"), "epe": row, "epe_geomean": geomean,
                  "label_free": label_free(method, held_out),
                  "seconds": round(time.perf_counter() - t0, 1)}
        print(json.dumps(record), flush=True)
        old = CURVE.read_text() if CURVE.is_file() else ""
        write_atomic(CURVE, old + json.dumps(record) + "\n")


if __name__ == "__main__":
    main()
