"""Footage cleaning (issue 13): scene cuts, letterbox bars, static pairs, on clips the tests make and on the
real footage in ../shared when it is there."""

import numpy as np
import pytest
from paths import FOOTAGE

from nccflow.core.io import write_image
from nccflow.data import FrameFolder, Video, from_spec
from nccflow.data.cleaning import CleaningConfig, clean_pairs, frame_summary, scene_cuts

H, W, BAR = 96, 128, 12


def _scene(seed: int, frames: int, step: int = 2) -> list[np.ndarray]:
    """A textured scene panning right by ``step`` px per frame inside black letterbox bars of BAR rows."""
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 256, (H // 8, (W + step * frames) // 8 + 1, 3)).astype(np.uint8)
    texture = np.kron(base, np.ones((8, 8, 1), np.uint8))  # blocks of 8 px survive video compression
    out = []
    for t in range(frames):
        frame = np.zeros((H, W, 3), np.uint8)
        frame[BAR:H - BAR] = texture[BAR:H - BAR, step * t:step * t + W]
        out.append(frame)
    return out


def _clip() -> list[np.ndarray]:
    """Six frames of one scene, a cut, five of another, then a repeated (duplicate) frame: 12 frames."""
    second = _scene(1, 5)
    return _scene(0, 6) + second + [second[-1].copy()]


def _write_folder(root, frames):
    root.mkdir()
    for t, frame in enumerate(frames):
        write_image(root / f"frame_{t}.png", frame)
    return root


def _write_video(path, frames):
    av = pytest.importorskip("av")
    with av.open(str(path), "w") as container:
        stream = container.add_stream("mpeg4", rate=10)
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.bit_rate = 4_000_000
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    return path


def _first_frames(dataset) -> list[int]:
    return [int(dataset[i]["meta"]["img1"].split("#")[-1]) if "#" in dataset[i]["meta"]["img1"]
            else int(dataset[i]["meta"]["name"].split("_")[-1]) for i in range(len(dataset))]


def test_the_pair_across_the_cut_is_dropped_and_the_bars_cropped(tmp_path):
    data = FrameFolder(_write_folder(tmp_path / "f", _clip()), cleaning=CleaningConfig())
    assert data.report["cuts"] == 1 and data.report["across_cut"] == 1
    assert _first_frames(data) == [0, 1, 2, 3, 4, 6, 7, 8, 9, 10]  # pair (5, 6) spans the cut
    assert data.box == (BAR, H - BAR, 0, W)
    assert data[0]["images"].shape == (2, 3, H - 2 * BAR, W)
    assert data[0]["images"][:, :, 0].mean() > 0.1  # no black bar row left


def test_a_stride_drops_every_pair_whose_frames_span_the_cut(tmp_path):
    data = FrameFolder(_write_folder(tmp_path / "f", _clip()), stride=3, cleaning=CleaningConfig())
    assert _first_frames(data) == [0, 1, 2, 6, 7, 8]  # (3, 6), (4, 7), (5, 8) span the cut


def test_static_pairs_are_skipped_only_when_asked(tmp_path):
    root = _write_folder(tmp_path / "f", _clip())
    assert 10 in _first_frames(FrameFolder(root, cleaning=CleaningConfig()))
    strict = FrameFolder(root, cleaning=CleaningConfig(skip_static=True))
    assert 10 not in _first_frames(strict) and strict.report["static"] == 1  # (10, 11) repeats a frame
    assert len(strict) == 9


def test_without_cleaning_every_pair_is_kept_whole(tmp_path):
    data = FrameFolder(_write_folder(tmp_path / "f", _clip()))  # what nccflow infer reads
    assert len(data) == 11 and data[0]["images"].shape[-2:] == (H, W)


def test_a_compressed_video_is_cleaned_the_same_way(tmp_path):
    path = _write_video(tmp_path / "clip.mp4", _clip())
    data = from_spec(f"video:{path}", CleaningConfig(skip_static=True))  # what training reads
    assert data.report["cuts"] == 1
    assert _first_frames(data) == [0, 1, 2, 3, 4, 6, 7, 8, 9]
    top, bottom, left, right = data.box
    assert abs(top - BAR) <= 2 and abs(bottom - (H - BAR)) <= 2 and (left, right) == (0, W)
    assert [s["meta"]["img1"] for s in data.stream()] == [data[i]["meta"]["img1"] for i in range(len(data))]
    assert len(Video(path)) == 11  # uncleaned


def test_fast_motion_is_not_a_cut():
    # 24 px per frame (a fifth of the width) changes the thumbnails a lot but not their colours
    frames = _scene(0, 6, step=24)
    summaries = [frame_summary(f) for f in frames]
    assert not scene_cuts(summaries, CleaningConfig()).any()
    keep, report = clean_pairs(summaries, 1, CleaningConfig(skip_static=True))
    assert keep == [0, 1, 2, 3, 4] and report["static"] == 0


def test_a_clip_without_bars_keeps_its_frame(tmp_path):
    frames = [np.full((H, W, 3), 40 + 10 * t, np.uint8) for t in range(3)]
    data = FrameFolder(_write_folder(tmp_path / "f", frames), cleaning=CleaningConfig())
    assert data.box is None and data.report["box"] == [0, H, 0, W]


@pytest.fixture(scope="module")
def permissive():
    root = FOOTAGE / "permissive"
    if not root.is_dir():
        pytest.skip(f"real footage not found at {root}")
    pytest.importorskip("av")
    return root


def test_the_sintel_trailer_cuts_and_letterbox(permissive):
    trailer = from_spec(f"video:{permissive}/sintel-trailer.mp4")
    # its README: picture rows 56-427 of 480; the bars are cropped, no picture row beyond a few is lost
    top, bottom, left, right = trailer.box
    assert 56 <= top <= 60 and 418 <= bottom <= 428 and (left, right) == (0, 848)
    # six hard cuts (checked by eye: the frames on both sides show different shots), each pair across one dropped
    assert trailer.report["cuts"] == 6 and len(trailer) == 651 - 6
    # the margin the thresholds sit in: histogram distance of every consecutive pair, cuts against the rest
    top, bottom, left, right = trailer.box  # the reader summarises the picture inside the bars
    summaries = [frame_summary(f[top:bottom, left:right]) for f in trailer.frames]
    distance = np.array([0.5 * np.abs(a.hist - b.hist).sum() for a, b in zip(summaries, summaries[1:])])
    cuts = scene_cuts(summaries, CleaningConfig())
    assert distance[cuts].min() > 0.35 and distance[~cuts].max() < 0.2


@pytest.mark.parametrize("clip", ["udacity-highway.mp4", "udacity-city.mp4", "davis-tennis", "sam2-bedroom",
                                  "sam2-cups.mp4", "sam2-coffee.mp4"])
def test_real_clips_without_cuts_keep_every_pair(permissive, clip):
    kind = "frames" if (permissive / clip).is_dir() else "video"
    data = from_spec(f"{kind}:{permissive}/{clip}")
    assert data.report["cuts"] == 0 and data.box is None and len(data) == data.report["pairs"]
