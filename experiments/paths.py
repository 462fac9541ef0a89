"""Where the experiments and the tests find the real benchmark samples (one definition for both)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# ../shared/data/samples beside the checkout: FlyingChairs, Sintel and KITTI 2015 pairs in the official layouts.
SAMPLES = ROOT.parent / "shared" / "data" / "samples"
# ../shared/data/footage beside the checkout: real clips without ground truth (permissive/ may feed shipped weights).
FOOTAGE = ROOT.parent / "shared" / "data" / "footage"
