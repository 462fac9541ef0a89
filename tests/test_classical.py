"""The classical candidates (nccflow.inference.classical): DIS wins where the network is wrong and is left out
where it cannot run, the dominant homography is found or not offered, and the driving split the homography's
thresholds were measured on has the flow of its frames."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import nccflow

from .networks import ConstantFlow


def test_a_classical_candidate_wins_where_the_network_is_wrong():
    """``classical=("dis",)``: OpenCV DIS's flow competes per pixel with the network's chains. A network that
    reports no motion on a pair shifted by 6 px gives 0 px alone and DIS's 6 px with the candidate."""
    grid = torch.rand(1, 3, 24, 32, generator=torch.Generator().manual_seed(3))
    frame = F.interpolate(grid, size=(192, 256), mode="bicubic", align_corners=False).clamp(0, 1)
    x1, x2 = frame[..., 8:-8, 8:-8], torch.roll(frame, 6, -1)[..., 8:-8, 8:-8]  # x2(p) = x1(p - 6): flow +6 px
    inner = (slice(None), slice(16, -16), slice(16, -16))
    for classical, expect in (((), 0.0), (("dis",), 6.0)):
        est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", classical=classical)
        flow = est.predict_batch(x1, x2).flow[0][inner]
        assert flow[0].median().item() == pytest.approx(expect, abs=0.3), classical
        assert flow[1].abs().median().item() < 0.3
    assert est.settings["classical"] == ["dis"]


def _homography_field(m: np.ndarray, h: int, w: int) -> torch.Tensor:
    """(1, 2, h, w) flow of the 3x3 homography ``m``: m p - p."""
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    q = np.tensordot(m, np.stack([xs, ys, np.ones_like(xs)]), 1)
    with np.errstate(divide="ignore", invalid="ignore"):  # a tilted plane's line at infinity may cross the frame
        return torch.from_numpy(np.stack([q[0] / q[2] - xs, q[1] / q[2] - ys]).astype(np.float32))[None]


def test_homography_flow_finds_the_dominant_homography_or_keeps_the_flow():
    """``homography_flow``: a flow that is one projective homography on 70 % of the frame (0.1 px noise) and
    another motion on the rest gives that homography's flow everywhere, the other region included; where the
    homography explains less than half of the flow (three bands moving apart), the flow comes back unchanged; per
    pair of a batch; non-finite flows and empty batches too."""
    from nccflow.inference.classical import HOMOGRAPHY_MIN_INLIERS, homography_flow

    h, w = 120, 160
    m = np.array([[1.03, 0.02, 6.0], [-0.01, 0.98, -4.0], [1e-4, -5e-5, 1.0]])
    truth = _homography_field(m, h, w)
    flow = truth + 0.1 * torch.randn(1, 2, h, w, generator=torch.Generator().manual_seed(0))
    flow[:, :, :60, :90] = torch.tensor([-20.0, 9.0]).view(1, 2, 1, 1)  # 28 % of the frame moves otherwise
    found = homography_flow(flow)
    assert (found - truth).abs().max() < 0.1
    bands = torch.zeros(1, 2, h, w)
    for i, shift in enumerate((-15.0, 0.0, 15.0)):  # each band a third: no homography explains half
        bands[:, 0, :, i * w // 3:(i + 1) * w // 3] = shift
    assert HOMOGRAPHY_MIN_INLIERS == 0.5 and torch.equal(homography_flow(bands), bands)
    lower = homography_flow(bands, min_inliers=0.3)  # a third is enough: one band's translation everywhere
    assert not torch.equal(lower, bands) and lower.std() < 1e-3
    assert min(float((lower - bands)[:, :, :, i * w // 3 + 2:(i + 1) * w // 3 - 2].abs().max()) for i in range(3)) < 1e-3
    both = homography_flow(torch.cat([flow, bands]))
    assert torch.allclose(both[0:1], found) and torch.equal(both[1:], bands)
    broken = flow.clone()
    broken[0, 0, 1, 1] = float("nan")  # a point of the fit's grid (every 2 px from 1 at this size)
    assert torch.equal(homography_flow(broken).nan_to_num(-1.0), broken.nan_to_num(-1.0))
    assert homography_flow(torch.zeros(0, 2, 8, 8, dtype=torch.float16)).dtype == torch.float32
    assert homography_flow(torch.zeros(0, 2, 8, 8)).shape == (0, 2, 8, 8)
    for bad, message in ((torch.zeros(1, 3, 8, 12), "floating"), (torch.zeros(2, 8, 12), "floating"),
                         (torch.zeros(1, 2, 8, 12, dtype=torch.int64), "floating")):
        with pytest.raises(ValueError, match=f"homography_flow: flow must be a {message}"):
            homography_flow(bad)
    for options in ({"points": 3}, {"threshold": 0.0}, {"min_inliers": 1.5}):
        with pytest.raises(ValueError, match="need points >= 4"):
            homography_flow(flow, **options)
    # a homography that maps part of a wide frame through the line at infinity (z <= 0 beyond x = 100): those
    # pixels keep the flow, the others get the homography's, clipped to 4 frame sides
    tilt = np.array([[1.0, 0.0, 2.0], [0.0, 1.0, 0.0], [-0.01, 0.0, 1.0]])
    wide = _homography_field(tilt, 40, 180).nan_to_num(0.0, 0.0, 0.0)
    wide[:, :, :, 100:] = 3.0  # beyond the homography's reach; the 56 % before x = 100 are its inliers
    found = homography_flow(wide, min_inliers=0.4)
    assert torch.isfinite(found).all() and found.abs().max() <= 4 * 180 and found.abs().max() > 700
    assert torch.equal(found[:, :, :, 100:], wide[:, :, :, 100:])
    assert (found - wide)[:, :, :, :60].abs().max() < 1e-2  # nearer the line at infinity errors grow as 1 / z
    assert homography_flow(torch.zeros(1, 2, 3, 3)).abs().max() < 1e-6  # 9 points: still a fit


def test_the_homography_candidate_follows_a_plane_and_stays_out_where_none_dominates(samples):
    """``classical=("dis", "homography")`` with a network that reports no motion: on a real Chairs frame warped by a
    known homography (motion 25-45 px), the choice follows the homography (85 % of the pixels within 0.1 px of the
    truth, against 55 % for the DIS-only choice); on a synthetic street (a camera driving forward, no dominant plane) the candidate is DIS's flow itself,
    and the answer is the DIS-only one to the bit."""
    from large_motion import driving_pair, warp_pair
    from paths import SAMPLE_GROUPS

    from nccflow.data import from_spec
    from nccflow.inference.classical import classical_flows

    frame = from_spec(SAMPLE_GROUPS["chairs 00001-00003"].format(samples))[1]["images"][0]
    m = np.array([[1.02, 0.01, 30.0], [-0.01, 1.02, -20.0], [2e-5, 0.0, 1.0]])
    pair = warp_pair(frame, m)
    x1, x2, valid = pair["images"][0:1], pair["images"][1:2], pair["valid"]

    def estimate(classical, a, b):
        est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", classical=classical)
        return est.predict_batch(a, b).flow

    def errors(flow):
        return (flow[0] - pair["flow"]).norm(dim=0)[valid]

    plane, dis_only = errors(estimate(("dis", "homography"), x1, x2)), errors(estimate(("dis",), x1, x2))
    within = float(plane.lt(0.1).float().mean()), float(dis_only.lt(0.1).float().mean())  # 0.85, 0.55 measured
    assert within[0] > 0.8 and within[1] < 0.65 and plane.mean() < 0.85 * dis_only.mean(), (within, plane.mean(),
                                                                                           dis_only.mean())
    rng = np.random.default_rng(0)
    textures = tuple(cv2_blur(rng.random((256, 256, 3)).astype(np.float32)) for _ in range(4))
    street = driving_pair(7, textures, size=(160, 480))["images"]  # DIS's flow: 33 % inliers of one homography
    a, b = street[0:1], street[1:2]
    dis, plane = classical_flows(["dis", "homography"], a, b)
    assert torch.equal(dis, plane)
    assert torch.equal(estimate(("dis", "homography"), a, b), estimate(("dis",), a, b))


def test_the_driving_split_has_the_flow_of_its_frames():
    """``synthetic-driving``'s flow is exact: frame 2 sampled at p + flow(p) gives frame 1 back on the valid pixels
    (bar the few that frame 2 occludes); zero flow, the flow's inverse and the flow 5 % too long do not."""
    from large_motion import driving_pair

    from nccflow.core.warping import backward_warp

    rng = np.random.default_rng(0)
    textures = tuple(cv2_blur(rng.random((256, 256, 3)).astype(np.float32)) for _ in range(4))
    sample = driving_pair(5, textures, size=(160, 480))
    x1, x2 = sample["images"][0:1], sample["images"][1:2]
    valid = sample["valid"]
    assert valid.float().mean() > 0.5 and sample["flow"].norm(dim=0)[valid].max() > 20

    def error(flow):
        return (backward_warp(x2, flow[None]) - x1).abs().mean(1)[0][valid].median().item()

    right, zero, inverse = error(sample["flow"]), error(torch.zeros_like(sample["flow"])), error(-sample["flow"])
    scaled = error(1.05 * sample["flow"])  # 5 % too long
    assert right < 0.005 and min(zero, inverse) > 4 * right and scaled > 2 * right, (right, zero, inverse, scaled)


def test_the_driving_split_as_the_experiments_build_it():
    """The first street of ``SyntheticDriving`` at its real size with its real textures (frames of the held-out
    clips): KITTI's 375x1242, motion beyond 100 px, and the same exactness as above."""
    from large_motion import SyntheticDriving
    from paths import FOOTAGE

    from nccflow.core.warping import backward_warp

    if not FOOTAGE.is_dir():
        pytest.skip(f"footage not found at {FOOTAGE}")
    sample = SyntheticDriving(1)[0]
    assert sample["images"].shape == (2, 3, 375, 1242) and sample["meta"]["dataset"] == "synthetic-driving"
    valid, flow = sample["valid"], sample["flow"]
    assert valid.float().mean() > 0.5 and flow.norm(dim=0)[valid].max() > 100
    x1, x2 = sample["images"][0:1], sample["images"][1:2]

    def error(f):
        return (backward_warp(x2, f[None]) - x1).abs().mean(1)[0][valid].median().item()

    assert error(flow) < 0.5 * min(error(torch.zeros_like(flow)), error(1.05 * flow))


def cv2_blur(image: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.GaussianBlur(image, (0, 0), 1.5)


def test_the_dis_candidate_is_left_out_where_dis_cannot_run_and_checks_its_inputs():
    """DIS refuses frames below 8 px a side (or 12 px both): the estimator leaves the candidate out there instead of
    failing; ``dis_flow`` itself names what is wrong and runs on torch's thread count."""
    import cv2

    from nccflow.inference.classical import classical_applies, dis_flow
    from nccflow.inference.refinement import opencv_threads

    est = nccflow.Estimator(ConstantFlow(0.0, 0.0), device="cpu", precision="float32", classical=("dis",))
    for h, w in ((8, 8), (5, 300), (11, 11), (1, 40)):
        assert not classical_applies("dis", h, w)
        flow = est.predict_batch(torch.rand(1, 3, h, w), torch.rand(1, 3, h, w)).flow
        assert flow.shape == (1, 2, h, w) and torch.isfinite(flow).all()
    assert classical_applies("dis", 8, 12) and dis_flow(torch.rand(2, 3, 8, 12), torch.rand(2, 3, 8, 12)).shape == (
        2, 2, 8, 12)
    assert dis_flow(torch.rand(0, 3, 32, 32), torch.rand(0, 3, 32, 32)).shape == (0, 2, 32, 32)
    for a, b, message in ((torch.rand(3, 32, 32), torch.rand(3, 32, 32), r"\(B, 3, H, W\)"),
                          (torch.rand(3, 3, 32, 32), torch.rand(2, 3, 32, 32), "same size"),
                          (torch.rand(1, 3, 32, 32) * 255, torch.rand(1, 3, 32, 32), r"in \[0, 1\]"),
                          (torch.rand(1, 3, 9, 9), torch.rand(1, 3, 9, 9), "DIS needs frames")):
        with pytest.raises(ValueError, match=message):
            dis_flow(a, b)
    threads, torch_threads = cv2.getNumThreads(), torch.get_num_threads()
    try:  # a process limited to one torch thread (a corpus worker) runs OpenCV on one, then gets its count back
        torch.set_num_threads(1)
        cv2.setNumThreads(2)
        with opencv_threads():
            assert cv2.getNumThreads() == 1
        assert cv2.getNumThreads() == 2
    finally:
        torch.set_num_threads(torch_threads)
        cv2.setNumThreads(threads)
