"""Stand-in datasets written in the official folder layouts (the one set of writers the tests share).

Sizes default to tiny frames; the recipe tests pass the real ones: Chairs 384x512, Sintel 436x1024,
KITTI 375x1242. Frames are smooth random textures (blocks of noise, bilinearly enlarged), which PNG
compresses well even at full size.
"""

import numpy as np

from nccflow.core.io import write_flow, write_image

CHAIRS, SINTEL, KITTI = (384, 512), (436, 1024), (375, 1242)


def image(rng, size=(8, 12)):
    h, w = size
    small = rng.random((max(2, h // 16), max(2, w // 16), 3))
    ys = np.linspace(0, small.shape[0] - 1, h)
    xs = np.linspace(0, small.shape[1] - 1, w)
    y0, x0 = np.floor(ys).astype(int), np.floor(xs).astype(int)
    y1, x1 = np.minimum(y0 + 1, small.shape[0] - 1), np.minimum(x0 + 1, small.shape[1] - 1)
    fy, fx = (ys - y0)[:, None, None], (xs - x0)[None, :, None]
    top = small[y0][:, x0] * (1 - fx) + small[y0][:, x1] * fx
    bottom = small[y1][:, x0] * (1 - fx) + small[y1][:, x1] * fx
    return ((top * (1 - fy) + bottom * fy) * 255).astype(np.uint8)


def flow(rng, size=(8, 12)):
    return rng.normal(size=(*size, 2)).astype(np.float32)


def write_chairs(root, rng, n=3, labels="1 1 2", size=(8, 12)):
    data = root / "FlyingChairs_release" / "data"
    data.mkdir(parents=True)
    for i in range(1, n + 1):
        write_image(data / f"{i:05d}_img1.ppm", image(rng, size))
        write_image(data / f"{i:05d}_img2.ppm", image(rng, size))
        write_flow(data / f"{i:05d}_flow.flo", flow(rng, size))
    (root / "FlyingChairs_release" / "FlyingChairs_train_val.txt").write_text("\n".join(labels.split()) + "\n")
    return root / "FlyingChairs_release"


def write_sintel(root, rng, scenes=("alley_1", "bamboo_2"), frames=3, size=(8, 12), splits=("training",)):
    for split in splits:
        for scene in scenes:
            for p in ("clean", "final"):
                d = root / split / p / scene
                d.mkdir(parents=True)
                for t in range(1, frames + 1):
                    write_image(d / f"frame_{t:04d}.png", image(rng, size))
            if split != "training":
                continue
            for folder in ("flow", "occlusions", "invalid"):
                (root / split / folder / scene).mkdir(parents=True)
            for t in range(1, frames):
                write_flow(root / split / "flow" / scene / f"frame_{t:04d}.flo", flow(rng, size))
                write_image(root / split / "occlusions" / scene / f"frame_{t:04d}.png",
                            np.where(rng.random(size) > 0.8, 255, 0).astype(np.uint8))
                write_image(root / split / "invalid" / scene / f"frame_{t:04d}.png", np.zeros(size, np.uint8))
    return root


def write_kitti(root, rng, folder="image_2", n=2, multiview=False, size=(8, 12), gt=("occ", "noc")):
    """KITTI flow (frames 10, 11) or multi-view (frames 00-20) layout; the ``flow_noc`` pixels are a subset of
    the ``flow_occ`` ones, as in KITTI."""
    img = root / "training" / folder
    img.mkdir(parents=True)
    for g in gt:
        (root / "training" / f"flow_{g}").mkdir()
    for i in range(n):
        for t in range(0, 21) if multiview else (10, 11):
            write_image(img / f"{i:06d}_{t:02d}.png", image(rng, size))
        f, valid = flow(rng, size), rng.random(size) > 0.3
        noc = valid & (rng.random(size) > 0.3)
        for g, v in (("occ", valid), ("noc", noc)):
            if g in gt:
                write_flow(root / "training" / f"flow_{g}" / f"{i:06d}_10.png", f, v)
    return root
