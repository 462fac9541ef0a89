from pathlib import Path

import numpy as np
import pytest
import torch

from nccflow.core.io import read_flow, read_image, write_flow, write_image
from nccflow.core.warping import backward_warp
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


def test_flyingchairs_reads_back_what_was_written(tmp_path):
    """Every image and flow the stand-in wrote, read back exactly, for the pairs of each split."""
    root = make_chairs(tmp_path, n=3, labels="1 2 1")
    rng = np.random.default_rng(7)
    written = {}
    for i in range(1, 4):  # overwrite the stand-in's files with arrays this test keeps
        a, b, f = image(rng, (8, 12)), image(rng, (8, 12)), flow(rng, (8, 12))
        write_image(root / "data" / f"{i:05d}_img1.ppm", a)
        write_image(root / "data" / f"{i:05d}_img2.ppm", b)
        write_flow(root / "data" / f"{i:05d}_flow.flo", f)
        written[f"{i:05d}"] = (a, b, f)
    train, val = FlyingChairs(root, "train"), FlyingChairs(root, "val")
    assert [s["meta"]["name"] for s in train] == ["00001", "00003"] and [s["meta"]["name"] for s in val] == ["00002"]
    assert len(FlyingChairs(root, "all")) == 3
    for s in [*train, *val]:
        a, b, f = written[s["meta"]["name"]]
        assert s["images"].dtype == torch.float32 and s["images"].shape == (2, 3, 8, 12)
        assert torch.equal(_bytes(s["images"]), torch.from_numpy(np.stack([a, b])).permute(0, 3, 1, 2))
        assert torch.equal(s["flow"], torch.from_numpy(f).permute(2, 0, 1)) and s["valid"].all()


def _bytes(images):
    return (images * 255).round().to(torch.uint8)


def _write_sintel_pair(root, scene, t, size, rng, invalid_pixels):
    h, w = size
    frames = {p: (image(rng, size), image(rng, size)) for p in ("clean", "final")}
    for p, (a, b) in frames.items():
        (root / "training" / p / scene).mkdir(parents=True, exist_ok=True)
        write_image(root / "training" / p / scene / f"frame_{t:04d}.png", a)
        write_image(root / "training" / p / scene / f"frame_{t + 1:04d}.png", b)
    f = flow(rng, size)
    occ = rng.random(size) > 0.7
    invalid = np.zeros(size, bool)
    invalid.flat[rng.choice(h * w, invalid_pixels, replace=False)] = True
    for folder in ("flow", "occlusions", "invalid"):
        (root / "training" / folder / scene).mkdir(parents=True, exist_ok=True)
    write_flow(root / "training" / "flow" / scene / f"frame_{t:04d}.flo", f)
    for folder, mask in (("occlusions", occ), ("invalid", invalid)):
        write_image(root / "training" / folder / scene / f"frame_{t:04d}.png", np.where(mask, 255, 0).astype(np.uint8))
    return frames, f, occ, invalid


def test_sintel_reads_back_what_was_written_and_keeps_every_pixel_valid(tmp_path):
    """Images, flow, occlusion and invalid masks read back exactly; ``valid`` is every pixel (Sintel's official
    EPE averages over all pixels) and the invalid mask travels beside it."""
    rng = np.random.default_rng(3)
    written = {scene: _write_sintel_pair(tmp_path, scene, 1, (8, 12), rng, 10) for scene in ("alley_1", "bamboo_2")}
    clean, both = Sintel(tmp_path, "training", "clean"), Sintel(tmp_path, "training", "both")
    assert len(clean) == 2 and len(both) == 4
    assert [i["name"] for i in both.items] == ["clean/alley_1/frame_0001", "clean/bamboo_2/frame_0001",
                                               "final/alley_1/frame_0001", "final/bamboo_2/frame_0001"]
    for s in both:
        pass_name, scene, _ = s["meta"]["name"].split("/")
        frames, f, occ, invalid = written[scene]
        assert torch.equal(_bytes(s["images"]), torch.from_numpy(np.stack(frames[pass_name])).permute(0, 3, 1, 2))
        assert torch.equal(s["flow"], torch.from_numpy(f).permute(2, 0, 1))
        assert torch.equal(s["occ"], torch.from_numpy(occ)) and torch.equal(s["invalid"], torch.from_numpy(invalid))
        assert s["valid"].all() and s["invalid"].sum() == 10


def test_sintel_epe_is_over_all_pixels_with_the_valid_only_figure_beside_it(tmp_path):
    """Zero flow against a ground truth of 1 px everywhere and 11 px on the 10 invalid pixels of 96: the
    official EPE is (86 + 110) / 96, the valid-only one 1."""
    from nccflow.evaluation.evaluate import evaluate, zero_flow_estimator

    rng = np.random.default_rng(4)
    _, _, _, invalid = _write_sintel_pair(tmp_path, "alley_1", 1, (8, 12), rng, 10)
    f = np.zeros((8, 12, 2), np.float32)
    f[..., 0] = np.where(invalid, 11.0, 1.0)
    write_flow(tmp_path / "training" / "flow" / "alley_1" / "frame_0001.flo", f)
    result = evaluate(zero_flow_estimator(), Sintel(tmp_path, "training", "clean"), progress=False)
    for agg in ("image", "pixel"):
        assert result[agg]["epe"] == pytest.approx((86 + 110) / 96) and result[agg]["epe_valid"] == pytest.approx(1.0)


def test_kitti_2015_and_2012_read_back_what_was_written(tmp_path):
    rng = np.random.default_rng(5)
    for reader, folder in ((KITTI2015, "image_2"), (KITTI2012, "colored_0")):
        root = write_kitti(tmp_path / folder, rng, folder=folder, n=2)
        ds = reader(root, "training")
        assert len(ds) == 2 and ds.gt_folders == "flow_occ+flow_noc"
        for i, s in enumerate(ds):
            a = read_image(root / "training" / folder / f"{i:06d}_10.png")
            f, valid = read_flow(root / "training" / "flow_occ" / f"{i:06d}_10.png")
            _, valid_noc = read_flow(root / "training" / "flow_noc" / f"{i:06d}_10.png")
            assert torch.equal(_bytes(s["images"][0]), torch.from_numpy(a).permute(2, 0, 1))
            assert torch.equal(s["valid"], torch.from_numpy(valid)) and 0 < s["valid"].float().mean() < 1
            assert torch.equal(s["flow"][:, s["valid"]], torch.from_numpy(f).permute(2, 0, 1)[:, s["valid"]])
            assert torch.equal(s["occ"], torch.from_numpy(~valid_noc))


def _write_multiview(root, rng, sequences=2, size=(8, 12)):
    for sub in ("training", "testing"):
        for folder in ("image_2", "image_3"):
            (root / sub / folder).mkdir(parents=True)
            for i in range(sequences):
                for t in range(21):
                    write_image(root / sub / folder / f"{i:06d}_{t:02d}.png", image(rng, size))
    return root


def test_kitti_multiview_reads_image_2_of_training_and_testing_without_frames_9_to_12(tmp_path):
    """UFlow's convert_KITTI_multiview_to_tfrecords.py: image_2 only, training and testing, frames 0-8 and
    13-20 (15 pairs per sequence); no pair of the default touches the evaluation frames 10 and 11 or their
    neighbours 9 and 12."""
    root = _write_multiview(tmp_path, np.random.default_rng(6))
    expected = [(t, t + 1) for t in range(20) if t + 1 <= 8 or t >= 13]
    assert len(expected) == 15
    train, test, both = (KITTIMultiview(root, split) for split in ("training", "testing", "all"))
    assert len(train) == len(test) == 2 * 15 and len(both) == 4 * 15
    for ds, subs in ((train, {"training"}), (test, {"testing"}), (both, {"training", "testing"})):
        pairs = [(Path(i["img1"]), Path(i["img2"])) for i in ds.items]
        assert {a.parent.name for a, _ in pairs} == {"image_2"} and {a.parent.parent.name for a, _ in pairs} == subs
        assert sorted({(int(a.stem[-2:]), int(b.stem[-2:])) for a, b in pairs}) == expected
        assert all(a.stem[:6] == b.stem[:6] for a, b in pairs)
    first = train[0]
    written = np.stack([read_image(train.items[0]["img1"]), read_image(train.items[0]["img2"])])
    assert torch.equal(_bytes(first["images"]), torch.from_numpy(written).permute(0, 3, 1, 2))
    assert "flow" not in first
    assert len(KITTIMultiview(root, "all", include_eval_frames=True)) == 4 * 20
    assert len(from_spec(f"kitti-multiview:{root}:all")) == 4 * 15
    with pytest.raises(ValueError, match="split"):
        KITTIMultiview(root, "train")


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
