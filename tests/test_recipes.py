"""The full-scale recipes in configs/ at the real image sizes: each runs two steps on stand-in datasets written in
the official layouts at the benchmarks' own sizes (Chairs 384x512, Sintel 436x1024, KITTI 375x1242), with its
own augmentation, network and validation settings, unmodified apart from the data paths and the step count;
chained as in the paper (chairs pre-training, then Sintel and KITTI from its best checkpoint)."""

from pathlib import Path

import numpy as np
import pytest
import torch

from nccflow.models.checkpoint import load_checkpoint
from nccflow.training.config import ConfigError, load_config
from nccflow.training.trainer import train

from .standins import CHAIRS, KITTI, SINTEL, write_chairs, write_kitti, write_sintel

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    rng = np.random.default_rng(0)
    write_chairs(root, rng, n=3, labels="1 1 2", size=CHAIRS)
    write_sintel(root / "Sintel", rng, scenes=("alley_1",), frames=3, size=SINTEL)
    write_kitti(root / "KITTI_multiview", rng, multiview=True, n=1, size=KITTI, gt=())
    write_kitti(root / "KITTI2015", rng, n=1, size=KITTI)
    return root


def _run(name, tmp_path, data, init=None):
    overrides = [f"data.train={data[0]}", f"data.val={data[1]}", "optim.steps=2", f"out_dir={tmp_path / name}"]
    if init is not None:
        overrides.append(f"init_from={init}")
    cfg = load_config(None, CONFIGS / f"{name}.yaml", overrides)
    return cfg, train(cfg, progress=False)


def test_recipes_run_at_the_real_sizes(layouts, tmp_path):
    root = layouts
    cfg, chairs = _run("chairs", tmp_path, (f"chairs:{root}/FlyingChairs_release:train",
                                            f"chairs:{root}/FlyingChairs_release:val"))
    assert cfg.augment.geometric.resize_to == (384, 512) and cfg.loss.penalty == "released"
    assert chairs.step == 2 and chairs.best_checkpoint.name == "best.pt"
    stored = load_checkpoint(chairs.last_checkpoint)
    assert stored["config"]["augment"]["geometric"]["resize_to"] == [384, 512] and set(stored["rng"]) == {"0"}

    cfg, sintel = _run("sintel", tmp_path, (f"sintel:{root}/Sintel:training",
                                            f"sintel-clean:{root}/Sintel:training+sintel-final:{root}/Sintel:training"),
                       init=chairs.best_checkpoint)
    assert cfg.augment.geometric.resize_to == (448, 1024) and cfg.augment.geometric.prob_flip_ud == 0.5
    assert sintel.step == 2 and set(sintel.best) == {"sintel-clean/epe", "sintel-final/epe"}
    assert all(Path(b["path"]).is_file() for b in sintel.best.values())
    val = [r for r in sintel.history if "val" in r][-1]["val"]
    assert set(val) == {"sintel-clean", "sintel-final"} and val["sintel-clean"]["epe_occ"] > 0

    cfg, kitti = _run("kitti", tmp_path, (f"kitti-multiview:{root}/KITTI_multiview:training",
                                          f"kitti2015:{root}/KITTI2015:training"), init=chairs.best_checkpoint)
    assert cfg.augment.geometric.resize_to == (640, 640) and cfg.loss.smooth_order == 2
    assert kitti.step == 2 and set(kitti.best) == {"kitti2015/epe", "kitti2015/flall"}
    val = [r for r in kitti.history if "val" in r][-1]["val"]["kitti2015"]
    assert val["epe_noc"] > 0 and "flall_noc" in val
    # The network sees the training size at evaluation too: the weights are UFlow-sized and finite.
    weights = load_checkpoint(kitti.last_checkpoint)["state_dict"]
    assert all(torch.isfinite(v).all() for v in weights.values())


def test_a_crop_larger_than_the_frames_is_one_clear_error(layouts, tmp_path):
    root = layouts
    cfg = load_config(None, CONFIGS / "kitti.yaml", [
        f"data.train=kitti-multiview:{root}/KITTI_multiview:training", "data.val=", "init_from=",
        "augment.geometric.resize_to=null", "augment.geometric.crop_size=[640,640]", f"out_dir={tmp_path / 'k'}"])
    with pytest.raises(ConfigError) as err:
        train(cfg, progress=False)
    message = str(err.value)
    assert "crop 640x640" in message and "375x1242" in message and "kitti-multiview:" in message
    assert not (tmp_path / "k" / "checkpoints").exists()


def test_the_footage_preset_runs_on_real_sized_clips(tmp_path):
    """The footage preset as it ships (init from synthetic-cpu, 256x384 crops, synthetic mix, cleaning) on a
    letterboxed 480x848 clip with a cut (the Sintel trailer's size) and a 540x960 clip at stride 2."""
    from nccflow.core.io import write_image

    rng = np.random.default_rng(0)

    def clip(folder, size, frames, bars=0, cut_at=None):
        folder.mkdir()
        h, w = size
        # two shots of different colours (a cut keeps the colours of a shot only by chance)
        scenes = [np.kron(rng.integers(lo, lo + 128, (h // 8 + 1, w // 8 + 4, 3)), np.ones((8, 8, 1))).astype(np.uint8)
                  for lo in (0, 128)]
        for t in range(frames):
            scene = scenes[int(cut_at is not None and t >= cut_at)]
            frame = scene[:h, 2 * t:2 * t + w].copy()
            frame[:bars], frame[h - bars:] = 0, 0
            write_image(folder / f"{t:04d}.png", frame)
        return folder

    trailer = clip(tmp_path / "trailer", (480, 848), 5, bars=56, cut_at=3)
    dashcam = clip(tmp_path / "dashcam", (540, 960), 4)
    spec = f"frames:{trailer}+frames:{dashcam}:2+synthetic:2000:0"
    cfg = load_config("footage", overrides=[f"data.train={spec}", "optim.steps=2", f"out_dir={tmp_path / 'run'}"])
    result = train(cfg, progress=False)
    assert result.step == 2 and not result.interrupted
    stored = load_checkpoint(result.last_checkpoint)
    assert stored["config"]["init_from"] == "synthetic-cpu" and stored["config"]["data"]["footage"]["skip_cuts"]
    from nccflow.data import from_spec

    trailer_set = from_spec(f"frames:{trailer}", cfg.data.footage)
    assert len(trailer_set) == 3 and trailer_set.box == (56, 424, 0, 848)  # (2, 3) crosses the cut
