"""``nccflow demo``: the whole method end to end on a fresh machine, with no dataset and no download.

Generates the built-in synthetic data, trains a small PWC-Net for a few minutes on the CPU with the full
unsupervised objective (census, smoothness, both geometric losses; no ground truth is used), evaluates it
on held-out synthetic pairs against their ground truth and against zero flow, and writes a markdown report
and result panels (image | estimated flow | ground truth | error).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

from ..core.io import write_image
from ..core.outputs import OutputFolder
from ..core.viz import make_panel
from ..data import SyntheticFlow
from ..evaluation.evaluate import evaluate, format_table, zero_flow_estimator
from ..inference.estimator import Estimator
from ..training.config import load_config
from ..training.trainer import train

__all__ = ["run_demo"]

log = logging.getLogger("nccflow.cli.demo")


def run_demo(out_dir: str | Path = "nccflow-demo", steps: int = 1200, test_pairs: int = 64, seed: int = 0,
             progress: bool = True, overwrite: bool = False) -> Path:
    """Train and evaluate the demo model; returns the path of the report (``out_dir/report.md``).

    An earlier demo in ``out_dir`` is refused unless ``overwrite`` (its run is then moved aside to
    ``out_dir/run.old-<time>``, its report and panels replaced, and its panels this demo does not write again
    removed). The folder is locked while the demo runs; its files are written atomically and recorded in its
    manifest."""
    out_dir = Path(out_dir)
    with OutputFolder(out_dir, overwrite, command="demo") as folder:
        return _run_demo(folder, out_dir, steps, test_pairs, seed, progress, overwrite)


def _run_demo(folder: OutputFolder, out_dir: Path, steps: int, test_pairs: int, seed: int, progress: bool,
              overwrite: bool) -> Path:
    report_path, *panel_paths = folder.claim(
        ["report.md", *(f"panels/pair_{i:02d}.png" for i in range(min(4, test_pairs)))])
    config = load_config("synthetic", overrides=[
        f"out_dir={out_dir / 'run'}", f"optim.steps={steps}", f"seed={seed}", "val_every=0",
        f"checkpoint_every={max(steps // 4, 1)}", "tensorboard=false",
    ])
    t0 = time.perf_counter()
    result = train(config, progress=progress, overwrite="move" if overwrite else None)
    train_time = time.perf_counter() - t0
    size = tuple(config.data.synthetic["size"])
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
        write_image(panel, make_panel(sample["images"][0].permute(1, 2, 0).numpy(), flow.permute(1, 2, 0).numpy(),
                                      sample["flow"].permute(1, 2, 0).numpy()), folder=folder)
    trained, zero = results["nccflow (trained)"]["image"]["epe"], results["zero flow"]["image"]["epe"]
    verdict = ("below" if trained < zero else "NOT below")
    report = folder.write_bytes(report_path, f"""# nccflow demo report

Trained a small PWC-Net ({config.model.options}) without ground truth for {result.step} steps
(batch {config.optim.batch_size}, {size[0]}x{size[1]}, Adam lr {config.optim.lr}) on the built-in synthetic
data ({config.data.train}), with census, smoothness and the NccFlow non-intersection and non-blocking losses
(self-supervision in the second half),
in {train_time / 60:.1f} minutes on this machine.

Evaluated on {test_pairs} held-out synthetic pairs (seed {10_000 + seed}, never seen in training) against their
exact ground truth:

{format_table(results)}

The trained model's end-point error ({trained:.3f} px, per-image mean) is {verdict} that of zero flow
({zero:.3f} px): {100 * (1 - trained / zero):.1f} % lower.

Panels (image | estimated flow | ground truth | error, 0-10 px black to white) are in `panels/`; the
checkpoint is `{result.last_checkpoint}`. This is a CPU-scale demonstration on synthetic data, not a
benchmark result.
""")
    return report
