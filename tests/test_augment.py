import numpy as np
import torch

from nccflow.core.warping import backward_warp
from nccflow.data.augment import GeometricConfig, PhotometricAugmentation, PhotometricConfig, random_geometric
from nccflow.models import cost_volume, cost_volume_naive


def test_photometric_same_for_both_frames_and_in_range():
    g = torch.Generator().manual_seed(0)
    img = torch.rand(3, 3, 16, 16, generator=g)
    a1, a2 = PhotometricAugmentation(PhotometricConfig(max_noise_std=0))(img, img.clone(), g)
    assert torch.equal(a1, a2)  # identical frames stay identical: parameters are shared within a pair
    n1, n2 = PhotometricAugmentation()(img, img.clone(), g)
    assert not torch.equal(n1, n2)  # but the sensor noise is drawn per frame
    assert a1.min() >= 0 and a1.max() <= 1 and not torch.allclose(a1, img)


def test_photometric_off_is_identity():
    cfg = PhotometricConfig(prob_channel_swap=0, max_hue_delta=0, brightness_delta=0, contrast_range=(1, 1),
                            saturation_range=(1, 1), max_noise_std=0)
    img = torch.rand(2, 3, 8, 8)
    a1, _ = PhotometricAugmentation(cfg)(img, img)
    assert torch.allclose(a1, img, atol=1e-6)


def test_hue_rotation_keeps_grey():
    cfg = PhotometricConfig(prob_channel_swap=0, brightness_delta=0, contrast_range=(1, 1), saturation_range=(1, 1),
                            max_noise_std=0)
    grey = torch.full((1, 3, 4, 4), 0.4)
    a1, _ = PhotometricAugmentation(cfg)(grey, grey)
    assert torch.allclose(a1, grey, atol=1e-5)


def _pair_with_flow():
    # Frame 2 is frame 1 shifted right by 2 px: flow +2 in x everywhere.
    rng = np.random.default_rng(0)
    base = torch.from_numpy(rng.random((3, 24, 40)).astype(np.float32))
    img2 = torch.zeros_like(base)
    img2[..., 2:] = base[..., :-2]
    flow = torch.zeros(2, 24, 40)
    flow[0] = 2.0
    return {"images": torch.stack([base, img2]), "flow": flow, "valid": torch.ones(24, 40, dtype=torch.bool)}


def test_geometric_flow_stays_consistent():
    sample = _pair_with_flow()
    for seed in range(4):
        out = random_geometric(sample, GeometricConfig(crop_size=(16, 24), prob_flip_lr=0.5, prob_flip_ud=0.5),
                               np.random.default_rng(seed))
        im1, im2 = out["images"][0][None], out["images"][1][None]
        warped = backward_warp(im2, out["flow"][None])
        inner = (slice(None), slice(None), slice(3, -3), slice(3, -3))
        assert torch.allclose(warped[inner], im1[inner], atol=1e-5)
        assert out["images"].shape == (2, 3, 16, 24) and out["flow"].shape == (2, 16, 24)


def test_geometric_flip_negates_u_and_scale_scales():
    sample = _pair_with_flow()
    out = random_geometric(sample, GeometricConfig(prob_flip_lr=1.0), np.random.default_rng(0))
    assert torch.all(out["flow"][0] == -2.0)
    out = random_geometric(sample, GeometricConfig(prob_flip_lr=0.0, scale_range=(2.0, 2.0)), np.random.default_rng(0))
    assert out["images"].shape[-2:] == (48, 80) and torch.allclose(out["flow"][0], torch.tensor(4.0))


def test_cost_volume_gradcheck():
    f1 = torch.randn(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    f2 = torch.randn(1, 3, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: cost_volume(a, b, 2), (f1, f2))
    assert torch.allclose(cost_volume(f1, f2, 2), cost_volume_naive(f1, f2, 2))


def test_resize_to_the_training_size_scales_the_flow():
    """UFlow's first step: a 436x1024 Sintel-sized pair resized to 448x1024 (and a KITTI-sized one to 640x640),
    the flow values scaled by the same factors, before flips and the crop to the same size."""
    import numpy as np
    import torch

    from nccflow.data.augment import GeometricConfig, random_geometric

    for (h, w), size in (((436, 1024), (448, 1024)), ((375, 1242), (640, 640))):
        flow = torch.stack([torch.full((h, w), 3.0), torch.full((h, w), -2.0)])
        sample = {"images": torch.rand(2, 3, h, w), "flow": flow, "valid": torch.ones(h, w, dtype=torch.bool)}
        out = random_geometric(sample, GeometricConfig(resize_to=size, prob_flip_lr=0.0), np.random.default_rng(0))
        assert out["images"].shape == (2, 3, *size) and out["valid"].shape == size
        assert torch.allclose(out["flow"][0], torch.tensor(3.0 * size[1] / w))
        assert torch.allclose(out["flow"][1], torch.tensor(-2.0 * size[0] / h))
    assert GeometricConfig(resize_to=(448, 1024)).crop_problem((436, 1024)) is None
    assert "crop 448x1024 is larger than the 436x1024" in GeometricConfig(crop_size=(448, 1024)).crop_problem((436, 1024))
