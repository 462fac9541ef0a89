"""Smoke test of the full-scale recipes in configs/: each runs two steps on tiny stand-in data written in the
official folder layouts, chained as in the paper (chairs pre-training -> Sintel and KITTI from its weights)."""

from pathlib import Path

import numpy as np
import pytest

from nccflow.config import load_config
from nccflow.io import write_flow, write_image
from nccflow.train import train

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
H, W = 64, 96
RNG = np.random.default_rng(0)


def _img():
    return (RNG.random((H, W, 3)) * 255).astype(np.uint8)


def _flo():
    return RNG.normal(size=(H, W, 2)).astype(np.float32)


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    root = tmp_path_factory.mktemp("datasets")
    chairs = root / "FlyingChairs_release"
    (chairs / "data").mkdir(parents=True)
    for i in (1, 2, 3):
        write_image(chairs / "data" / f"{i:05d}_img1.ppm", _img())
        write_image(chairs / "data" / f"{i:05d}_img2.ppm", _img())
        write_flow(chairs / "data" / f"{i:05d}_flow.flo", _flo())
    (chairs / "FlyingChairs_train_val.txt").write_text("1\n1\n2\n")
    sintel = root / "Sintel"
    for split in ("training", "test"):
        for p in ("clean", "final"):
            d = sintel / split / p / "alley_1"
            d.mkdir(parents=True)
            for t in (1, 2, 3):
                write_image(d / f"frame_{t:04d}.png", _img())
    (sintel / "training" / "flow" / "alley_1").mkdir(parents=True)
    for t in (1, 2):
        write_flow(sintel / "training" / "flow" / "alley_1" / f"frame_{t:04d}.flo", _flo())
    mv = root / "KITTI_multiview" / "training" / "image_2"
    mv.mkdir(parents=True)
    for t in range(21):
        write_image(mv / f"000000_{t:02d}.png", _img())
    kitti = root / "KITTI2015" / "training"
    (kitti / "image_2").mkdir(parents=True)
    (kitti / "flow_occ").mkdir()
    write_image(kitti / "image_2" / "000000_10.png", _img())
    write_image(kitti / "image_2" / "000000_11.png", _img())
    write_flow(kitti / "flow_occ" / "000000_10.png", _flo(), RNG.random((H, W)) > 0.8)
    return root


def _run(name, layouts, tmp_path, extra):
    overrides = ["optim.steps=2", "val_every=2", "checkpoint_every=0", "data.workers=0", "tensorboard=false",
                 f"augment.geometric.crop_size=[{H},{W}]", "data.val_max_samples=1", "loss.selfsup_crop=8", f"out_dir={tmp_path / name}",
                 *extra]
    cfg = load_config(None, CONFIGS / f"{name}.yaml", overrides)
    return cfg, train(cfg, progress=False)


def test_recipes_chain(layouts, tmp_path):
    cfg, chairs = _run("chairs", layouts, tmp_path, [
        f"data.train=chairs:{layouts}/FlyingChairs_release:train", f"data.val=chairs:{layouts}/FlyingChairs_release:val"])
    assert cfg.optim.lr == 1e-4 and cfg.optim.schedule == "constant" and cfg.loss.occlusion == "wang"
    assert chairs.step == 2 and chairs.last_checkpoint.is_file() and chairs.best_checkpoint.is_file()
    init = f"init_from={chairs.best_checkpoint}"
    cfg, sintel = _run("sintel", layouts, tmp_path, [
        f"data.train=sintel:{layouts}/Sintel:test", f"data.val=sintel-clean:{layouts}/Sintel:training", init])
    assert cfg.optim.schedule == "exponential" and sintel.step == 2
    cfg, kitti = _run("kitti", layouts, tmp_path, [
        f"data.train=kitti-multiview:{layouts}/KITTI_multiview:training",
        f"data.val=kitti2015:{layouts}/KITTI2015:training", init])
    assert cfg.loss.occlusion == "brox" and cfg.loss.smooth_order == 2 and kitti.step == 2
