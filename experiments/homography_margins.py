"""How much less evidence the dominant homography needs than the other candidates (footage-cpu's
``homography_margins``, issue 20): the default's per-pixel choice under a grid of margins, on every group with
ground truth and on the held-out clips at large strides.

    python experiments/homography_margins.py > experiments/homography_margins.txt

With the shipped ``footage-cpu`` model and its default inference (float32), the homography of DIS's flow is kept
at a pixel, on the pairs where it dominates, unless DIS costs less than (1 - D) times its local census error (plus
the colour term) or a network chain less than (1 - N) times it
(:func:`nccflow.inference.choice.preferred_lowest`); (0, 0) is the plain lowest cost, the 0.6.0 default.
The candidates do not depend on the margins, so each pair's are computed once (the estimator's own
``_candidates``) and every grid point runs the estimator's own choice and refinement on them.

Columns: per-image EPE (px) on the real samples (Chairs 00001-00003, Sintel alley_1 clean / final, KITTI 2015
000000), ``synthetic-large`` (8 pairs, 436x1024, motions up to ~200 px), ``footage-warped`` (12 real held-out frames
under known homographies, 20-200 px: homographies by construction, so they favour the candidate), and
``synthetic-driving`` (8 streets, where no homography dominates); then the label-free photometric error and
forward-backward inconsistency on the 12 held-out clips at strides 4 and 8 (``footage-strided``, the mean over
clips; photo 1 % worse is the most a default may cost there), and the largest ratio of one clip's photometric
error to its error without margins (the first row). About 20 minutes on the 2-core CPU.
"""

from __future__ import annotations

import hashlib
import os
import platform
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from large_motion import SyntheticDriving, WarpedFootage, footage_strided, synthetic_large  # noqa: E402
from paths import SAMPLE_GROUPS, SAMPLES  # noqa: E402

from nccflow import Estimator, load_estimator  # noqa: E402
from nccflow.data import from_spec  # noqa: E402
from nccflow.evaluation.evaluate import evaluate  # noqa: E402
from nccflow.inference.choice import check_margins  # noqa: E402

MARGINS_DIS = (0.0, 0.2, 0.3, 0.4, 0.5, 0.6)
MARGINS_CHAIN = (0.0, 0.1, 0.15, 0.2, 0.25)


class CachedCandidates(Estimator):
    """An estimator whose candidates (the chains, DIS, the homography) are computed once per input batch, in a
    cache shared by the estimators of every grid point."""

    def __init__(self, *args, cache: dict, **kwargs):
        super().__init__(*args, **kwargs)
        self._cache = cache

    def _candidates(self, x1, x2):
        key = hashlib.sha1(x1.numpy().tobytes() + x2.numpy().tobytes()).hexdigest()
        if key not in self._cache:
            self._cache[key] = super()._candidates(x1, x2)
        return self._cache[key]


@torch.no_grad()
def main() -> None:
    shipped = load_estimator("footage-cpu", device="cpu", precision="float32")
    settings = {k: v for k, v in shipped.settings.items() if k not in ("precision", "homography_margins")}
    cache: dict = {}
    truth = {g: from_spec(s.format(SAMPLES)) for g, s in SAMPLE_GROUPS.items()}
    truth |= {"synthetic-large": synthetic_large(8), "footage-warped": WarpedFootage(per_clip=2),
              "synthetic-driving": SyntheticDriving(8)}
    clips = footage_strided(pairs_per_clip=1)
    print(f"# python experiments/homography_margins.py; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cores, torch {torch.__version__}, OpenCV {cv2.__version__}, python "
          f"{platform.python_version()}")
    print(f"# footage-cpu, settings but the margins: {settings}")
    print(f"# EPE px on: {', '.join(truth)}; photo / fb: mean over the {len(clips)} held-out clips "
          f"({', '.join(clips)}), label-free")
    short = ["chairs", "sintel-cl", "sintel-fi", "kitti", "synth", "warped", "streets"]
    print(f"{'D':>4} {'N':>5} " + " ".join(f"{c:>9}" for c in short) + f" {'mean7':>7} {'photo':>7} {'fb':>7} {'worst':>6}")
    first = None
    for d in MARGINS_DIS:
        for n in MARGINS_CHAIN:
            est = CachedCandidates(shipped.model, device="cpu", precision="float32", cache=cache,
                                   homography_margins=check_margins((d, n), 3), **settings)
            epe = [evaluate(est, ds, progress=False)["image"]["epe"] for ds in truth.values()]
            free = [evaluate(est, ds, progress=False)["label_free"] for ds in clips.values()]
            photo, fb = (float(np.mean([r[k] for r in free])) for k in ("photo", "fb"))
            first = first or [r["photo"] for r in free]
            worst = max(r["photo"] / p for r, p in zip(free, first))
            print(f"{d:4.2f} {n:5.2f} " + " ".join(f"{e:9.3f}" for e in epe) +
                  f" {float(np.mean(epe)):7.3f} {photo:7.3f} {fb:7.3f} {worst:6.3f}", flush=True)


if __name__ == "__main__":
    main()
