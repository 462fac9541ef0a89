"""Slow, independent references of the census loss (eq. (1)) and the edge-aware smoothness (eq. (2)): plain
float64 loops over pixels, written from the paper's equations and from the definitions in UFlow's
``uflow_utils.py`` (``census_transform``, ``soft_hamming``, ``zero_mask_border``, ``census_loss``,
``image_grads`` and the ``smooth1`` / ``smooth2`` terms of ``compute_loss``), never from nccflow's helpers.

The constants are written out here on purpose, so that a change to one in ``nccflow.losses`` makes the
tests that compare with these loops fail:

* census: grey = 0.2989 R + 0.5870 G + 0.1140 B (``tf.image.rgb_to_grayscale``) times 255; a 7x7 patch with
  zero outside the frame ('SAME' convolution); each difference d to the centre normalised as
  d / sqrt(0.81 + d^2); soft Hamming sum_k e_k / (0.1 + e_k), e_k the squared difference of the two
  descriptors; the robust penalty (|x| + 0.01)^0.4; the mask's 3-pixel border zeroed; the loss
  sum(rho * mask) / (sum(mask) + 1e-6).
* smoothness: edge weight exp(-mu * mean_c |I_c(p + s) - I_c(p)|) = exp(-(mu / 3) sum_c |dI_c|), mu = 150,
  s = 1 for the first order and 2 for the second; |f(x+1) - f(x)| and |f(x+2) - 2 f(x+1) + f(x)|; the mean
  over pixels and both flow channels, then the mean of the x and y terms; the image brought to the flow's
  resolution by averaging blocks (UFlow's two bilinear halvings of an image whose sides are multiples of 4
  are exactly 4x4 block means).
"""

import math

import numpy as np

GREY = (0.2989, 0.5870, 0.1140)
PATCH = 7


def grey255(image):
    """(3, H, W) RGB in [0, 1] -> (H, W) grey levels in [0, 255], float64."""
    return 255.0 * sum(GREY[c] * np.asarray(image[c], np.float64) for c in range(3))


def census_descriptor(grey, y, x, patch=PATCH):
    """The soft census descriptor of pixel (y, x): patch * patch values d / sqrt(0.81 + d^2), row by row,
    d = I(neighbour) - I(centre) with I = 0 outside the frame."""
    h, w = grey.shape
    r = patch // 2
    out = []
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            yy, xx = y + dy, x + dx
            neighbour = grey[yy, xx] if 0 <= yy < h and 0 <= xx < w else 0.0
            d = neighbour - grey[y, x]
            out.append(d / math.sqrt(0.81 + d * d))
    return out


def soft_hamming(t1, t2):
    """sum_k (t1_k - t2_k)^2 / (0.1 + (t1_k - t2_k)^2) of two descriptors."""
    total = 0.0
    for a, b in zip(t1, t2):
        e = (a - b) ** 2
        total += e / (0.1 + e)
    return total


def census_hamming(image1, image2, patch=PATCH):
    """(H, W) soft Hamming distance of the census descriptors of two (3, H, W) images, pixel by pixel."""
    g1, g2 = grey255(image1), grey255(image2)
    h, w = g1.shape
    out = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            out[y, x] = soft_hamming(census_descriptor(g1, y, x, patch), census_descriptor(g2, y, x, patch))
    return out


def census_loss(image1, image2, mask, patch=PATCH):
    """UFlow's census loss of one (3, H, W) pair with an (H, W) mask: sum(rho(hamming) * mask') /
    (sum(mask') + 1e-6), mask' the mask with its patch // 2 border set to 0."""
    ham = census_hamming(image1, image2, patch)
    h, w = ham.shape
    r = patch // 2
    num = den = 0.0
    for y in range(h):
        for x in range(w):
            m = float(mask[y, x]) if r <= y < h - r and r <= x < w - r else 0.0
            num += (abs(ham[y, x]) + 0.01) ** 0.4 * m
            den += m
    return num / (den + 1e-6)


def block_mean(image, factor):
    """(C, H, W) -> (C, H / factor, W / factor): the mean of each factor x factor block."""
    c, h, w = image.shape
    out = np.zeros((c, h // factor, w // factor))
    for k in range(c):
        for y in range(h // factor):
            for x in range(w // factor):
                out[k, y, x] = np.mean(image[k, y * factor:(y + 1) * factor, x * factor:(x + 1) * factor])
    return out


def smoothness(flow, image, order=1, mu=150.0):
    """Eq. (2) of the paper with UFlow's weighting for a batch: flow (B, 2, h, w), image (B, 3, H, W) with H and
    W the same multiple of h and w (block means bring it to the flow's size). Returns a float."""
    b_, _, h, w = flow.shape
    factor = image.shape[-2] // h
    sx = sy = 0.0
    for b in range(b_):
        img = block_mean(np.asarray(image[b], np.float64), factor) if factor > 1 else np.asarray(image[b], np.float64)
        for c in range(2):
            f = flow[b, c]
            for y in range(h):
                for x in range(w - order):
                    weight = math.exp(-mu * np.mean([abs(img[k, y, x + order] - img[k, y, x]) for k in range(3)]))
                    d = f[y, x + 1] - f[y, x] if order == 1 else f[y, x + 2] - 2 * f[y, x + 1] + f[y, x]
                    sx += weight * abs(d)
            for y in range(h - order):
                for x in range(w):
                    weight = math.exp(-mu * np.mean([abs(img[k, y + order, x] - img[k, y, x]) for k in range(3)]))
                    d = f[y + 1, x] - f[y, x] if order == 1 else f[y + 2, x] - 2 * f[y + 1, x] + f[y, x]
                    sy += weight * abs(d)
    return 0.5 * (sx / (b_ * 2 * h * (w - order)) + sy / (b_ * 2 * (h - order) * w))
