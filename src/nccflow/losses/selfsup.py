"""Teacher-student self-supervision (DDFlow / SelFlow; UFlow's variant), the L_dist term of eq. (3).

The teacher is the network on the full, un-augmented images (no gradient); the student sees the same
images cropped by ``crop`` pixels on each side and resized back. The student's flow at 1/4 is pulled
towards the teacher's flow of the same region where the teacher is forward-backward consistent and the
student is not (UFlow's Gaussian masks, sigma 0.003 for the teacher and 0.03 for the student).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from ..core.warping import backward_warp, in_frame_mask, resize_flow

__all__ = ["fb_consistency", "crop_and_resize", "selfsup_loss"]


def fb_consistency(forward_flow: Tensor, backward_flow: Tensor, sigma: float) -> Tensor:
    """(B, 1, h, w) Gaussian consistency exp(-|f + b_w|^2 / (sigma^2 (h^2 + w^2))) (UFlow's 'gaussian')."""
    h, w = forward_flow.shape[-2:]
    bw = backward_warp(backward_flow, forward_flow)
    sq = ((forward_flow + bw) ** 2).sum(1, keepdim=True)
    return torch.exp(-sq / (sigma**2 * (h**2 + w**2)))


def crop_and_resize(images: Tensor, crop: int) -> Tensor:
    """Remove ``crop`` pixels on every side of (B, C, H, W) images and resize them back to (H, W)."""
    h, w = images.shape[-2:]
    inner = images[..., crop:h - crop, crop:w - crop]
    return F.interpolate(inner, size=(h, w), mode="bilinear", align_corners=False)


def selfsup_loss(teacher_fw: Tensor, teacher_bw: Tensor, student_fw: Tensor, student_bw: Tensor,
                 crop_fraction: tuple[float, float], sigma_teacher: float = 0.003,
                 sigma_student: float = 0.03) -> Tensor:
    """Self-supervision loss of the student's forward flow.

    Args:
        teacher_fw, teacher_bw: (B, 2, h, w) teacher flows at 1/4 of the full images (no gradient needed).
        student_fw, student_bw: (B, 2, h, w) student flows at 1/4 of the cropped-and-resized images.
        crop_fraction: (crop_y / H, crop_x / W) of the crop; must cut whole pixels at the flow resolution.

    Returns:
        Scalar: sum(mask * robust_l1(teacher - student)) / (B h w), robust_l1(x) = sqrt(x^2 + 0.001^2),
        mask = teacher consistency x teacher in-frame x (1 - student consistency x student in-frame), without
        gradient (UFlow's ``compute_loss``: the in-frame masks are the validity of the warps).
    """
    h, w = teacher_fw.shape[-2:]
    cy, cx = int(round(crop_fraction[0] * h)), int(round(crop_fraction[1] * w))
    with torch.no_grad():
        t_fw, t_bw = teacher_fw.detach(), teacher_bw.detach()
        # UFlow's masks: consistent and inside the frame for the teacher, not both for the student.
        teacher_conf = (fb_consistency(t_fw, t_bw, sigma_teacher) * in_frame_mask(t_fw))[..., cy:h - cy, cx:w - cx]
        teacher_conf = F.interpolate(teacher_conf, size=student_fw.shape[-2:], mode="bilinear",
                                     align_corners=False)
        target = resize_flow(t_fw[..., cy:h - cy, cx:w - cx], tuple(student_fw.shape[-2:]))
        s_fw = student_fw.detach()
        student_conf = fb_consistency(s_fw, student_bw.detach(), sigma_student) * in_frame_mask(s_fw)
        mask = teacher_conf * (1.0 - student_conf)
    error = torch.sqrt((target - student_fw) ** 2 + 0.001**2)
    return (mask * error).sum() / mask.numel()
