import struct
import warnings

import cv2
import numpy as np
import pytest

from nccflow.core.io import FlowFormatError, read_flow, read_image, read_sintel_mask, write_flow, write_image


@pytest.fixture
def rng():
    return np.random.default_rng(0)


@pytest.mark.parametrize("ext", [".flo", ".pfm"])
def test_exact_round_trip(tmp_path, rng, ext):
    flow = (rng.normal(size=(7, 11, 2)) * 30).astype(np.float32)
    write_flow(tmp_path / f"f{ext}", flow)
    back, valid = read_flow(tmp_path / f"f{ext}")
    assert back.dtype == np.float32 and back.shape == (7, 11, 2)
    np.testing.assert_array_equal(back, flow)
    assert valid.all()


@pytest.mark.parametrize("ext", [".flo", ".pfm", ".png"])
def test_invalid_pixels_round_trip(tmp_path, rng, ext):
    flow = (rng.normal(size=(5, 6, 2)) * 10).astype(np.float32)
    valid = rng.random((5, 6)) > 0.3
    write_flow(tmp_path / f"f{ext}", flow, valid)
    back, v = read_flow(tmp_path / f"f{ext}")
    np.testing.assert_array_equal(v, valid)
    assert (back[~valid] == 0).all()


def test_kitti_png_round_trip_within_one_64th(tmp_path, rng):
    flow = rng.uniform(-500, 500, size=(9, 13, 2)).astype(np.float32)
    write_flow(tmp_path / "k.png", flow)
    back, valid = read_flow(tmp_path / "k.png")
    assert valid.all()
    assert np.abs(back - flow).max() <= 1 / 128 + 1e-6


def test_kitti_png_clipping_is_reported(tmp_path):
    flow = np.zeros((4, 4, 2), np.float32)
    flow[0, 0, 0] = 700
    flow[1, 1, 1] = -900
    with pytest.warns(UserWarning, match="2 valid pixel"):
        write_flow(tmp_path / "k.png", flow)
    back, _ = read_flow(tmp_path / "k.png")
    assert back[0, 0, 0] == pytest.approx(511.984375) and back[1, 1, 1] == -512


def test_kitti_png_decodes_known_raw_values(tmp_path):
    raw = np.zeros((2, 3, 3), np.uint16)
    raw[0, 0] = (2**15 + 64, 2**15 - 128, 1)  # u = 1, v = -2
    raw[1, 2] = (2**15 + 32, 2**15, 1)  # u = 0.5, v = 0
    raw[0, 1] = (2**15 + 6400, 2**15, 0)  # not valid
    cv2.imwrite(str(tmp_path / "k.png"), raw[..., ::-1])  # an independent writer (OpenCV, BGR order)
    flow, valid = read_flow(tmp_path / "k.png")
    assert valid.tolist() == [[True, False, False], [False, False, True]]
    assert flow[0, 0].tolist() == [1.0, -2.0] and flow[1, 2].tolist() == [0.5, 0.0]


def test_pfm_bottom_up_and_big_endian(tmp_path):
    data = np.arange(2 * 3 * 3, dtype=">f4").reshape(2, 3, 3)  # stored rows: bottom row first
    (tmp_path / "be.pfm").write_bytes(b"PF\n3 2\n1.0\n" + data.tobytes())
    flow, valid = read_flow(tmp_path / "be.pfm")
    assert valid.all()
    np.testing.assert_array_equal(flow[0], data[1, :, :2])  # top row of the image = last stored row
    np.testing.assert_array_equal(flow[1], data[0, :, :2])


def test_flo_unknown_values_are_invalid(tmp_path):
    flow = np.ones((2, 2, 2), np.float32)
    flow[0, 1, 0] = 1e10
    flow[1, 0, 1] = np.nan
    with open(tmp_path / "u.flo", "wb") as f:
        f.write(struct.pack("<fii", 202021.25, 2, 2) + flow.astype("<f4").tobytes())
    back, valid = read_flow(tmp_path / "u.flo")
    assert valid.tolist() == [[True, False], [False, True]]
    assert np.isfinite(back).all()


# ------------------------------------------------------------------------- real files written by others
def test_real_flyingchairs_flo(samples):
    flow, valid = read_flow(samples / "FlyingChairs_release/data/00001_flow.flo")
    assert flow.shape == (384, 512, 2) and valid.all()
    assert 0 < np.abs(flow).max() < 200


def test_real_sintel_flo_and_masks(samples):
    root = samples / "Sintel/training"
    flow, valid = read_flow(root / "flow/alley_1/frame_0002.flo")
    assert flow.shape == (436, 1024, 2) and valid.all()
    occ = read_sintel_mask(root / "occlusions/alley_1/frame_0002.png")
    inv = read_sintel_mask(root / "invalid/alley_1/frame_0002.png")
    assert occ.shape == inv.shape == (436, 1024) and occ.dtype == bool
    assert 0 < occ.mean() < 0.5


def test_real_kitti_png_matches_opencv(samples):
    path = samples / "KITTI2015/training/flow_occ/000000_10.png"
    flow, valid = read_flow(path)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)[..., ::-1].astype(np.float64)  # BGR -> RGB, 16 bit
    assert flow.shape == (375, 1242, 2)
    np.testing.assert_array_equal(valid, raw[..., 2] > 0)
    np.testing.assert_allclose(flow[valid], (raw[valid][:, :2] - 2**15) / 64)
    assert 0.1 < valid.mean() < 0.3  # sparse LiDAR ground truth


def test_real_images(samples):
    assert read_image(samples / "FlyingChairs_release/data/00001_img1.ppm").shape == (384, 512, 3)
    im = read_image(samples / "KITTI2015/training/image_2/000000_10.png")
    assert im.shape == (375, 1242, 3) and im.dtype == np.uint8
    ref = cv2.imread(str(samples / "Sintel/training/clean/alley_1/frame_0002.png"))[..., ::-1]
    np.testing.assert_array_equal(read_image(samples / "Sintel/training/clean/alley_1/frame_0002.png"), ref)


def test_grey_image_expanded(tmp_path):
    write_image(tmp_path / "g.png", np.arange(12, dtype=np.uint8).reshape(3, 4))
    im = read_image(tmp_path / "g.png")
    assert im.shape == (3, 4, 3) and (im[..., 0] == im[..., 2]).all()


# ------------------------------------------------------------------------------------------ bad input
def test_missing_file(tmp_path):
    with pytest.raises(FlowFormatError, match="no such file"):
        read_flow(tmp_path / "nope.flo")


def test_empty_file(tmp_path):
    (tmp_path / "e.flo").write_bytes(b"")
    with pytest.raises(FlowFormatError, match="empty"):
        read_flow(tmp_path / "e.flo")


def test_wrong_magic(tmp_path):
    (tmp_path / "m.flo").write_bytes(struct.pack("<fii", 1.0, 2, 2) + bytes(32))
    with pytest.raises(FlowFormatError, match="magic"):
        read_flow(tmp_path / "m.flo")


def test_truncated_flo(tmp_path):
    (tmp_path / "t.flo").write_bytes(struct.pack("<fii", 202021.25, 4, 4) + bytes(40))
    with pytest.raises(FlowFormatError, match="truncated"):
        read_flow(tmp_path / "t.flo")


def test_absurd_dimensions(tmp_path):
    (tmp_path / "a.flo").write_bytes(struct.pack("<fii", 202021.25, -3, 10**7) + bytes(8))
    with pytest.raises(FlowFormatError, match="absurd dimensions"):
        read_flow(tmp_path / "a.flo")


def test_8bit_png_is_not_kitti_flow(tmp_path):
    write_image(tmp_path / "x.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(FlowFormatError, match="16-bit"):
        read_flow(tmp_path / "x.png")


def test_corrupt_png(tmp_path):
    (tmp_path / "c.png").write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(20))
    with pytest.raises(FlowFormatError, match="c.png"):
        read_flow(tmp_path / "c.png")
    with pytest.raises(FlowFormatError, match="c.png"):
        read_image(tmp_path / "c.png")


def test_truncated_pfm_and_bad_header(tmp_path):
    (tmp_path / "t.pfm").write_bytes(b"PF\n3 2\n-1.0\n" + bytes(10))
    with pytest.raises(FlowFormatError, match="data bytes"):
        read_flow(tmp_path / "t.pfm")
    (tmp_path / "h.pfm").write_bytes(b"P6\n3 2\n255\n" + bytes(18))
    with pytest.raises(FlowFormatError, match="not a PFM"):
        read_flow(tmp_path / "h.pfm")


def test_unknown_extension_and_bad_shape(tmp_path):
    with pytest.raises(FlowFormatError, match="extension"):
        read_flow(tmp_path / "x.txt")
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        write_flow(tmp_path / "x.flo", np.zeros((3, 3)))


def test_error_is_value_error():
    assert issubclass(FlowFormatError, ValueError)


def test_no_warning_in_range(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        write_flow(tmp_path / "k.png", np.full((2, 2, 2), 511.0, np.float32))
    flow, valid = read_flow(tmp_path / "k.png")
    assert np.allclose(flow, 511.0, atol=1 / 64) and valid.all()  # the largest in-range value survives
