"""The full-scale recipes in configs/ at the real image sizes: each runs two steps on stand-in datasets written in
the official layouts at the benchmarks' own sizes (Chairs 384x512, Sintel 436x1024, KITTI 375x1242), with its
own augmentation, network and validation settings, unmodified apart from the data paths and the step count;
chained as in the paper (chairs pre-training, then Sintel and KITTI from its best checkpoint)."""

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import nccflow.training.trainer as trainer_module
from nccflow.models.checkpoint import load_checkpoint
from nccflow.models.pwc import PWCFlow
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
    multiview = write_kitti(root / "KITTI_multiview", rng, multiview=True, n=1, size=KITTI, gt=())
    # testing/ too, so that the preset's split 'all' (training and testing, as UFlow) has both to read
    shutil.copytree(multiview / "training" / "image_2", multiview / "testing" / "image_2")
    write_kitti(root / "KITTI2015", rng, n=1, size=KITTI)
    return root


class NetworkSpy:
    """Records every PWCFlow call of a run: training mode and input size, and the weights at the run's first
    training call (before any optimiser step, so the weights the run started from)."""

    def __init__(self, monkeypatch):
        self.calls, self.first_weights = [], None
        real, spy = PWCFlow.forward, self

        def forward(model, image1, image2, *args, **kwargs):
            if model.training and spy.first_weights is None:
                spy.first_weights = {k: v.detach().clone() for k, v in model.state_dict().items()}
            spy.calls.append((model.training, tuple(image1.shape[-2:])))
            return real(model, image1, image2, *args, **kwargs)

        monkeypatch.setattr(PWCFlow, "forward", forward)

    def reset(self):
        self.calls, self.first_weights = [], None

    def evaluation_sizes(self):
        return {size for training, size in self.calls if not training}


def _run(name, tmp_path, data, init=None):
    overrides = [f"data.train={data[0]}", f"data.val={data[1]}", "optim.steps=2", f"out_dir={tmp_path / name}"]
    if init is not None:
        overrides.append(f"init_from={init}")
    cfg = load_config(None, CONFIGS / f"{name}.yaml", overrides)
    return cfg, train(cfg, progress=False)


RECIPE_MUTATIONS = (
    "src/nccflow/training/trainer.py, Trainer.validate: `size=training_size({...})` -> `size=None` (validation at "
    "the frames' own size, padded: KITTI's 375x1242 runs as 384x1248)",
    "src/nccflow/training/trainer.py, Trainer._build_model: drop `self._load_init(cfg.init_from)` (stage 2 from "
    "scratch)",
    "src/nccflow/training/config.py, kitti preset: data.train `kitti-multiview:data/KITTI2015_multiview:all` -> "
    "`...:training` (half the multi-view pairs)",
)


def test_recipes_run_at_the_real_sizes(layouts, tmp_path, monkeypatch):
    """The three stages as the paper chains them, at the benchmarks' sizes: every validation call of the network
    runs at the preset's training size (the size ``nccflow eval`` uses), the first training step of Sintel and
    KITTI starts from the chairs stage's best weights exactly, and KITTI trains on the preset's own spec, split
    ``all`` (training/ and testing/ of the multi-view frames: 15 pairs each). Fails on each of
    ``RECIPE_MUTATIONS``."""
    root = layouts
    spy = NetworkSpy(monkeypatch)
    built = {}
    real_from_spec = trainer_module.from_spec

    def from_spec(spec, *args, **kwargs):
        built[spec] = real_from_spec(spec, *args, **kwargs)
        return built[spec]

    monkeypatch.setattr(trainer_module, "from_spec", from_spec)

    cfg, chairs = _run("chairs", tmp_path, (f"chairs:{root}/FlyingChairs_release:train",
                                            f"chairs:{root}/FlyingChairs_release:val"))
    assert cfg.augment.geometric.resize_to == (384, 512) and cfg.loss.penalty == "released"
    assert chairs.step == 2 and chairs.best_checkpoint.name == "best.pt"
    stored = load_checkpoint(chairs.last_checkpoint)
    assert stored["config"]["augment"]["geometric"]["resize_to"] == [384, 512] and set(stored["rng"]) == {"0"}
    assert spy.evaluation_sizes() == {(384, 512)}
    best_chairs = load_checkpoint(chairs.best_checkpoint)["state_dict"]

    spy.reset()
    cfg, sintel = _run("sintel", tmp_path, (f"sintel:{root}/Sintel:training",
                                            f"sintel-clean:{root}/Sintel:training+sintel-final:{root}/Sintel:training"),
                       init=chairs.best_checkpoint)
    assert cfg.augment.geometric.resize_to == (448, 1024) and cfg.augment.geometric.prob_flip_ud == 0.5
    assert sintel.step == 2 and set(sintel.best) == {"sintel-clean/epe", "sintel-final/epe"}
    assert all(Path(b["path"]).is_file() for b in sintel.best.values())
    val = [r for r in sintel.history if "val" in r][-1]["val"]
    assert set(val) == {"sintel-clean", "sintel-final"} and val["sintel-clean"]["epe_occ"] > 0
    assert spy.evaluation_sizes() == {(448, 1024)}  # (padding 436 to 448 would give the same; KITTI tells them apart)
    assert spy.first_weights.keys() == best_chairs.keys()
    assert all(torch.equal(spy.first_weights[k], v) for k, v in best_chairs.items()), "sintel did not start from chairs"

    spy.reset()
    preset_train = load_config("kitti").data.train
    assert preset_train == "kitti-multiview:data/KITTI2015_multiview:all"
    kitti_train = preset_train.replace("data/KITTI2015_multiview", f"{root}/KITTI_multiview")
    cfg, kitti = _run("kitti", tmp_path, (kitti_train, f"kitti2015:{root}/KITTI2015:training"),
                      init=chairs.best_checkpoint)
    assert cfg.augment.geometric.resize_to == (640, 640) and cfg.loss.smooth_order == 2
    assert kitti.step == 2 and set(kitti.best) == {"kitti2015/epe", "kitti2015/flall"}
    val = [r for r in kitti.history if "val" in r][-1]["val"]["kitti2015"]
    assert val["epe_noc"] > 0 and "flall_noc" in val
    assert spy.evaluation_sizes() == {(640, 640)}  # the 375x1242 frames resized to the training size
    assert all(torch.equal(spy.first_weights[k], v) for k, v in best_chairs.items()), "kitti did not start from chairs"
    assert len(built[kitti_train]) == 30  # 15 pairs of training/ and 15 of testing/
    assert load_checkpoint(kitti.last_checkpoint)["config"]["data"]["train"] == kitti_train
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
