"""``nccflow demo``: the whole method end to end on a fresh machine, with no dataset and no download.

Generates the built-in synthetic data, trains a small PWC-Net on the CPU with the unsupervised objective
(census, smoothness, both geometric losses, and self-supervision in the second half of the run; no ground truth
is used), evaluates it on held-out synthetic pairs against their ground truth and against zero flow, and writes
a markdown report and labelled result panels (frame | estimated flow | ground truth | error, with the colour key
and the error scale).

The demo tells the truth about itself: it measures its first steps and says up front how long training will take
on this machine (a step after self-supervision starts costs about twice one before it:
``experiments/synthetic_cpu_facts.txt``); ``minutes`` shortens the run to fit a budget (the self-supervised
half shrinks with it); the report states the steps that ran and which losses were active; an interrupted demo
(Ctrl-C, SIGTERM) writes no report and says so.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import time
from pathlib import Path

from ..core.io import write_image
from ..core.outputs import OutputFolder
from ..core.viz import labelled_panel
from ..data import SyntheticFlow
from ..evaluation.evaluate import evaluate, format_table, zero_flow_estimator
from ..inference.estimator import Estimator
from ..training.config import load_config
from ..training.trainer import Trainer

__all__ = ["run_demo", "DemoInterrupted"]

log = logging.getLogger("nccflow.cli.demo")
_PROBE_STEPS = 2  # run before the estimate: the first warms up, the second is timed
_SELFSUP_COST = 2.0  # a self-supervised step's time over a plain one (experiments/synthetic_cpu_facts.txt: 1.56/0.78)


class DemoInterrupted(KeyboardInterrupt):
    """The demo was interrupted (Ctrl-C or SIGTERM) during training: no report was written."""


def _say(text: str) -> None:
    print(f"demo: {text}", file=sys.stderr, flush=True)


def _minutes(seconds: float) -> str:
    return f"{seconds / 60:.1f} min" if seconds >= 90 else f"{seconds:.0f} s"


def _training_seconds(rate: float, start: int, end: int, selfsup_from: int | None) -> float:
    """Seconds for steps ``start`` to ``end`` at ``rate`` s per plain step, self-supervised steps costing more."""
    if selfsup_from is None or selfsup_from >= end:
        return rate * (end - start)
    plain = max(0, min(end, selfsup_from) - start)
    return rate * (plain + _SELFSUP_COST * (end - start - plain))


def _fitting_steps(rate: float, done: int, budget: float, fraction: float | None) -> int:
    """The most steps whose training fits ``budget`` seconds from now (``done`` steps trained), self-supervision
    starting at ``fraction`` of them."""
    lo, hi = done, done + 10**7
    while lo < hi:  # the time is increasing in the length
        mid = (lo + hi + 1) // 2
        start = None if fraction is None else round(fraction * mid)
        if _training_seconds(rate, done, mid, start) <= budget:
            lo = mid
        else:
            hi = mid - 1
    return max(lo, done + 1)


def run_demo(out_dir: str | Path = "nccflow-demo", steps: int = 1200, test_pairs: int = 64, seed: int = 0,
             progress: bool = True, overwrite: bool = False, minutes: float | None = None) -> Path:
    """Train and evaluate the demo model; returns the path of the report (``out_dir/report.md``).

    Args:
        out_dir: the demo's folder (``report.md``, ``panels/``, the training run in ``run/``).
        steps: training steps (at most; see ``minutes``).
        test_pairs: held-out synthetic pairs to evaluate on (the first four get panels).
        seed: the training seed (the test pairs use ``10000 + seed``).
        progress: progress bar and the up-front estimate.
        overwrite: replace an earlier demo in ``out_dir`` (its run is moved aside to ``out_dir/run.old-<time>``,
            its report and panels replaced, its panels this demo does not write again removed).
        minutes: a time budget for training: after the first steps are timed, the run is shortened to the steps
            that fit (self-supervision still starts at half of them), and it stops at the budget if this machine
            slows down meanwhile.

    Raises:
        DemoInterrupted: Ctrl-C or SIGTERM during training (a checkpoint of the last step is kept in ``run/``; no
            report is written).

    The folder is locked while the demo runs; its files are written atomically and recorded in its manifest.
    """
    out_dir = Path(out_dir)
    with OutputFolder(out_dir, overwrite, command="demo") as folder:
        return _run_demo(folder, out_dir, steps, test_pairs, seed, progress, overwrite, minutes)


def _train(config, steps: int, minutes: float | None, progress: bool, overwrite: bool) -> tuple[object, dict]:
    """Train the demo's run; returns the last result and what ran (planned and trained steps, the rate, the
    self-supervision start, whether the budget shortened or stopped it)."""
    t0 = time.monotonic()
    deadline = None if minutes is None else t0 + 60.0 * minutes
    fraction = config.selfsup_start_fraction
    facts = {"planned": steps, "length": steps, "budget_cut": False, "stopped_at_budget": False}
    trainer = Trainer(config, progress=progress, overwrite="move" if overwrite else None)
    try:
        result = trainer.run(max_steps=1)  # the first step warms up; the next is timed
        if not result.interrupted and steps > _PROBE_STEPS:
            result = trainer.run(max_steps=_PROBE_STEPS - 1)
        timed = [r["steps_per_s"] for r in result.history[-1:] if r.get("steps_per_s")]
        rate = 1.0 / timed[0] if timed else time.monotonic() - t0
        facts["rate"] = rate
        if not result.interrupted and trainer.step < steps:
            length = steps
            if deadline is not None:
                fit = _fitting_steps(rate, trainer.step, deadline - time.monotonic(), fraction)
                if fit < steps:
                    length, facts["budget_cut"] = fit, True
            loss = trainer.config.loss
            start = (round(fraction * length) if fraction is not None else loss.selfsup_start_step) \
                if loss.selfsup > 0 else None
            estimate = _training_seconds(rate, trainer.step, length, start) + time.monotonic() - t0
            what = f" (of --steps {steps}: what fits --minutes {minutes:g})" if length < steps else ""
            selfsup = "" if start is None else f"; self-supervised steps, after {start}, about {_SELFSUP_COST:g}x"
            _say(f"training {length} steps{what}: about {_minutes(estimate)} on this machine ({rate:.2f} s a step "
                 f"measured{selfsup}), then the evaluation. --minutes M or --steps N shorten it; Ctrl-C stops it "
                 "(no report)")
            if length != steps:  # the schedule (self-supervision from half the run) follows the new length
                trainer.close()
                short = dataclasses.replace(config, optim=dataclasses.replace(config.optim, steps=length))
                trainer = Trainer(short, resume=True, progress=progress)
            facts["length"] = length
            result = trainer.run(deadline=deadline)
            facts["stopped_at_budget"] = not result.interrupted and result.step < length
        loss = trainer.config.loss
        facts["selfsup_from"] = loss.selfsup_start_step if loss.selfsup > 0 else None
        facts["occlusion_from"] = loss.occlusion_after_steps if loss.occlusion != "none" else None
        facts["config"] = trainer.config
    finally:
        trainer.close()
    facts["seconds"] = time.monotonic() - t0
    if result.interrupted:
        raise DemoInterrupted(f"training stopped at step {result.step}; no report was written (the run's last "
                              f"checkpoint: {result.last_checkpoint})")
    return result, facts


def _what_ran(facts: dict, step: int) -> str:
    """The sentence of the report on the losses that were active, from the steps that actually ran."""
    cfg = facts["config"]
    terms = [name for name, weight in (("census", cfg.loss.census), ("smoothness", cfg.loss.smooth),
                                       ("the NccFlow non-intersection", cfg.loss.non_intersection),
                                       ("non-blocking", cfg.loss.non_blocking)) if weight > 0]
    text = ", ".join(terms[:-1]) + f" and {terms[-1]} losses" if len(terms) > 1 else f"{terms[0]} loss"
    # Steps are counted from 0: a term that starts at step k is active in the last (step - k) of the steps trained.
    occ = facts["occlusion_from"]
    if occ is not None:
        text += (f" (occlusion masking in the last {step - occ} of them)" if occ < step else
                 f" (occlusion masking never: it starts after {occ} steps)")
    start = facts["selfsup_from"]
    if start is None:
        text += "; no self-supervision (its weight is 0)"
    elif start < step:
        text += f"; self-supervision in the last {step - start} of the {step} training steps"
    else:
        text += f"; self-supervision did not run (it starts after {start} steps; training stopped at {step})"
    return text


def _run_demo(folder: OutputFolder, out_dir: Path, steps: int, test_pairs: int, seed: int, progress: bool,
              overwrite: bool, minutes: float | None) -> Path:
    report_path, *panel_paths = folder.claim(
        ["report.md", *(f"panels/pair_{i:02d}.png" for i in range(min(4, test_pairs)))])
    config = load_config("synthetic", overrides=[
        f"out_dir={out_dir / 'run'}", f"optim.steps={steps}", f"seed={seed}", "val_every=0",
        f"checkpoint_every={max(steps // 4, 1)}", "tensorboard=false",
    ])
    result, facts = _train(config, steps, minutes, progress, overwrite)
    config = facts["config"]
    size = tuple(config.data.synthetic["size"])
    _say(f"trained {result.step} steps in {_minutes(facts['seconds'])}; evaluating on {test_pairs} held-out pairs")
    test = SyntheticFlow(test_pairs, seed=10_000 + seed, size=size)
    from ..models.checkpoint import load_checkpoint, model_from_checkpoint

    model = model_from_checkpoint(load_checkpoint(result.last_checkpoint), result.last_checkpoint)
    estimator = Estimator(model, device="cpu")
    results = {
        "nccflow (trained)": evaluate(estimator, test, progress=False),
        "zero flow": evaluate(zero_flow_estimator(), test, progress=False),
    }
    for i, panel in enumerate(panel_paths):
        sample = test[i]
        flow = estimator.predict_batch(sample["images"][0:1], sample["images"][1:2]).flow[0]
        gt = sample["flow"]
        title = (f"held-out pair {i:02d}: EPE {float((flow - gt).norm(dim=0).mean()):.2f} px "
                 f"(zero flow {float(gt.norm(dim=0).mean()):.2f} px), after {result.step} training steps")
        write_image(panel, labelled_panel(sample["images"][0].permute(1, 2, 0).numpy(), flow.permute(1, 2, 0).numpy(),
                                          gt.permute(1, 2, 0).numpy(), title=title), folder=folder)
    trained, zero = results["nccflow (trained)"]["image"]["epe"], results["zero flow"]["image"]["epe"]
    verdict = ("below" if trained < zero else "NOT below")
    change = f"{100 * (1 - trained / zero):.1f} % lower" if trained < zero else \
        f"{100 * (trained / zero - 1):.1f} % higher (too few steps, or a failed run)"
    length = facts["length"]
    if facts["stopped_at_budget"]:
        how = (f"{result.step} steps (stopped at the --minutes {minutes:g} budget; {length} were planned, "
               f"--steps {steps})")
    elif facts["budget_cut"]:
        how = f"{result.step} steps (of --steps {steps}: what fits --minutes {minutes:g} at the measured speed)"
    else:
        how = f"{result.step} steps"
    report = folder.write_bytes(report_path, f"""# nccflow demo report

Trained a small PWC-Net ({config.model.options}) without ground truth for {how}
(batch {config.optim.batch_size}, {size[0]}x{size[1]}, Adam lr {config.optim.lr}) on the built-in synthetic
data ({config.data.train}), with {_what_ran(facts, result.step)},
in {facts['seconds'] / 60:.1f} minutes on this machine ({facts['rate']:.2f} s per step measured at the start).

Evaluated on {test_pairs} held-out synthetic pairs (seed {10_000 + seed}, never seen in training) against their
exact ground truth:

{format_table(results)}

The trained model's end-point error ({trained:.3f} px, per-image mean) is {verdict} that of zero flow
({zero:.3f} px): {change}.

Panels are in `panels/`: each shows the first frame, the estimated flow, the ground-truth flow (both in the
colour key drawn below them: hue = direction, saturation = speed) and the end-point error (black 0 px, through
red and yellow, to white at 10 px or more). The checkpoint is `{result.last_checkpoint}`. This is a CPU-scale
demonstration on synthetic data, not a benchmark result.
""")
    return report
