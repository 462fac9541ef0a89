import numpy as np
import pytest
import torch

from nccflow.data import (
    KITTI2012,
    KITTI2015,
    DatasetLayoutError,
    FlyingChairs,
    FrameFolder,
    KITTIMultiview,
    Sintel,
    SyntheticFlow,
    Video,
    export_chairs_layout,
    from_spec,
)
from nccflow.data.synthetic import SyntheticConfig, render_pair
from nccflow.io import write_flow, write_image
from nccflow.warping import backward_warp

from .helpers import write_moving_bar_video
from .standins import flow, image, write_chairs, write_kitti, write_sintel

RNG = np.random.default_rng(0)


def _img(h=8, w=12):
    return image(RNG, (h, w))


def _flow(h=8, w=12):
    return flow(RNG, (h, w))


def make_chairs(root, n=3, labels="1 1 2"):
    return write_chairs(root, RNG, n, labels)


def make_sintel(root, scenes=("alley_1", "bamboo_2"), frames=3):
    return write_sintel(root, RNG, scenes, frames)


def make_kitti(root, folder="image_2", n=2, multiview=False):
    return write_kitti(root, RNG, folder, n, multiview)


def test_flyingchairs_layout_and_split(tmp_path):
    root = make_chairs(tmp_path)
    train, val = FlyingChairs(root, "train"), FlyingChairs(root, "val")
    assert len(train) == 2 and len(val) == 1 and len(FlyingChairs(root, "all")) == 3
    s = train[1]
    assert s["images"].shape == (2, 3, 8, 12) and s["flow"].shape == (2, 8, 12) and s["valid"].all()
    assert s["meta"]["name"] == "00002" and 0 <= s["images"].min() and s["images"].max() <= 1


def test_sintel_pairs_passes_and_masks(tmp_path):
    root = make_sintel(tmp_path)
    clean = Sintel(root, "training", "clean")
    assert len(clean) == 4  # 2 scenes x (3 frames -> 2 pairs)
    assert len(Sintel(root, "training", "both")) == 8
    s = clean[0]
    assert s["occ"].dtype == torch.bool and s["occ"].shape == (8, 12) and "valid" in s
    assert clean.items[0]["name"] == "clean/alley_1/frame_0001"


def test_kitti_2015_2012_and_multiview(tmp_path):
    k15 = KITTI2015(make_kitti(tmp_path / "k15"), "training")
    assert len(k15) == 2 and 0 < k15[0]["valid"].float().mean() < 1
    k12 = KITTI2012(make_kitti(tmp_path / "k12", folder="colored_0"))
    assert len(k12) == 2
    mv = KITTIMultiview(make_kitti(tmp_path / "mv", multiview=True))
    assert len(mv) == 2 * 19  # 20 consecutive pairs per sequence, minus the evaluation pair 10 -> 11
    assert "flow" not in mv[0]


def test_real_samples(samples):
    chairs = from_spec(f"chairs:{samples}/FlyingChairs_release:train")
    assert len(chairs) == 2 and chairs[0]["images"].shape == (2, 3, 384, 512)
    sintel = from_spec(f"sintel-final:{samples}/Sintel:training")
    s = sintel[0]
    assert len(sintel) == 1 and s["flow"].shape == (2, 436, 1024) and s["occ"].any()
    kitti = from_spec(f"kitti2015:{samples}/KITTI2015:training")
    k = kitti[0]
    assert k["images"].shape == (2, 3, 375, 1242) and 0.1 < k["valid"].float().mean() < 0.3
    mix = from_spec(f"chairs:{samples}/FlyingChairs_release:all+sintel:{samples}/Sintel")
    assert len(mix) == 3 + 2


def test_bad_layouts_are_reported(tmp_path):
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        Sintel(tmp_path / "nowhere")
    root = make_sintel(tmp_path / "s")
    (root / "training" / "flow" / "bamboo_2" / "frame_0002.flo").unlink()  # half-downloaded
    with pytest.raises(DatasetLayoutError, match="frame_0002.flo: missing ground truth"):
        Sintel(root)
    chairs = make_chairs(tmp_path / "c")
    (chairs / "data" / "00002_flow.flo").unlink()
    with pytest.raises(DatasetLayoutError, match="00002_flow.flo: missing"):
        FlyingChairs(chairs, "all")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetLayoutError, match="empty"):
        FrameFolder(tmp_path / "empty")
    with pytest.raises(ValueError, match="unknown name"):
        from_spec("flyingchairs:/x")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "a.png").write_bytes(b"not a png")
    (broken / "b.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="a.png"):
        FrameFolder(broken)[0]


def test_frame_folder_natural_order_and_stride(tmp_path):
    for t in (1, 2, 10):
        write_image(tmp_path / f"frame_{t}.png", _img())
    ds = FrameFolder(tmp_path)
    assert [i["name"] for i in ds.items] == ["frame_1", "frame_2"]
    assert len(FrameFolder(tmp_path, stride=2)) == 1


def test_video(tmp_path):
    pytest.importorskip("av")
    path = tmp_path / "clip.mp4"
    write_moving_bar_video(path, frames=5)
    video = Video(path)
    assert len(video) == 4 and video[0]["images"].shape == (2, 3, 48, 64)
    # the spec cleans the clip: the columns the bar never reaches are black in every frame, like pillarbox bars
    cleaned = from_spec(f"video:{path}")
    top, bottom, left, right = cleaned.box
    assert (top, bottom) == (0, 48) and 8 <= left <= 11 and 34 <= right <= 38 and len(cleaned) == 4
    assert len(Video(path, stride=2)) == 3
    (tmp_path / "bad.mp4").write_bytes(b"\x00" * 100)
    with pytest.raises(ValueError, match="bad.mp4"):
        Video(tmp_path / "bad.mp4")


def test_synthetic_deterministic_and_held_out():
    a, b = SyntheticFlow(4, seed=1, size=(64, 96)), SyntheticFlow(4, seed=1, size=(64, 96))
    assert torch.equal(a[2]["images"], b[2]["images"]) and torch.equal(a[2]["flow"], b[2]["flow"])
    c = SyntheticFlow(4, seed=2, size=(64, 96))
    assert not torch.equal(a[0]["images"], c[0]["images"])


def test_synthetic_ground_truth_warps_frame2_onto_frame1():
    errors, occluded = [], []
    for seed in range(6):
        s = render_pair(seed, SyntheticConfig(size=(96, 128)))
        im1, im2 = s["images"][0][None], s["images"][1][None]
        vis = ~s["occ"]
        err = (backward_warp(im2, s["flow"][None])[0] - im1[0]).abs().mean(0)
        errors.append(err[vis].mean().item())
        occluded.append(err[~vis].mean().item() if (~vis).any() else np.nan)
        # Backward flow and occlusion are exact too.
        err_bw = (backward_warp(im1, s["flow_bw"][None])[0] - im2[0]).abs().mean(0)
        assert err_bw[~s["occ_bw"]].mean() < 0.03
    assert np.mean(errors) < 0.02  # only the mild photometric change and bilinear resampling remain
    assert np.nanmean(occluded) > 5 * np.mean(errors)  # occluded pixels really are the ones that do not match


def test_synthetic_covers_small_and_large_motion():
    cfg = SyntheticConfig(size=(96, 128))
    mags = [render_pair(s, cfg)["flow"].norm(dim=0) for s in range(20)]
    largest = max(m.max().item() for m in mags)
    assert largest > 0.6 * 128 / 8 and min(m.median().item() for m in mags) < 3


def test_export_chairs_layout_round_trip(tmp_path):
    ds = SyntheticFlow(3, seed=5, size=(32, 48))
    export_chairs_layout(ds, tmp_path / "out", progress=False)
    back = FlyingChairs(tmp_path / "out", "train")
    assert len(back) == 3
    assert torch.allclose(back[1]["flow"], ds[1]["flow"])
    assert (back[1]["images"] - ds[1]["images"]).abs().max() <= 1 / 255 + 1e-6
    with pytest.raises(FileExistsError, match="overwrite"):
        export_chairs_layout(ds, tmp_path / "out", progress=False)


def test_flyingthings3d_layout(tmp_path):
    from nccflow.data import FlyingThings3D

    seq = tmp_path / "frames_cleanpass" / "TRAIN" / "A" / "0000" / "left"
    flows = tmp_path / "optical_flow" / "TRAIN" / "A" / "0000" / "into_future" / "left"
    seq.mkdir(parents=True)
    flows.mkdir(parents=True)
    for t in (6, 7, 8):
        write_image(seq / f"{t:04d}.png", _img())
        write_flow(flows / f"OpticalFlowIntoFuture_{t:04d}_L.pfm", _flow())
    ds = FlyingThings3D(tmp_path)
    assert len(ds) == 2 and ds[1]["flow"].shape == (2, 8, 12)
    assert ds.items[0]["name"] == "A/0000/0006"
