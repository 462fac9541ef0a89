"""Where the experiments and the tests find the real benchmark samples (one definition for both)."""

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# ../shared/data/samples beside the checkout: FlyingChairs, Sintel and KITTI 2015 pairs in the official layouts.
SAMPLES = ROOT.parent / "shared" / "data" / "samples"
# ../shared/data/footage beside the checkout: real clips without ground truth (permissive/ may feed shipped weights).
FOOTAGE = ROOT.parent / "shared" / "data" / "footage"
# The real samples as groups of dataset specs ({} is SAMPLES): the rows of every results table on them.
SAMPLE_GROUPS = {"chairs 00001-00003": "chairs:{}/FlyingChairs_release:all",
                 "sintel clean alley_1": "sintel-clean:{}/Sintel:training",
                 "sintel final alley_1": "sintel-final:{}/Sintel:training",
                 "kitti 2015 000000": "kitti2015:{}/KITTI2015:training"}
