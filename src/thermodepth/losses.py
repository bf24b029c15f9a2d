"""Self-supervised training losses, paper Eq. (3)–(9), and a supervised scale-invariant loss.

For one target/reference pair (paper notation, ``I`` = the loss image, see below):

- L_pe, Eq. (4): ``γ/2 · (1 − SSIM(I_t, Ĩ_t)) + (1 − γ) · |I_t − Ĩ_t|`` per pixel, SSIM on 3×3
  windows with reflection padding (Monodepth2). Without SSIM, L_pe is the L1 term alone
  (upstream's ``with_ssim=False``).
- G_diff, Eq. (6): ``|D̃_t − D'_t| / (D̃_t + D'_t)``, inputs from
  :func:`thermodepth.geometry.depth_consistency_warp`.
- L_gc, Eq. (7): mean of G_diff over the valid projected points V_p.
- L_rec, Eq. (9): mean over V_p of ``M_gp · M_sp · L_pe`` with ``M_gp = 1 − G_diff`` and
  ``M_sp = [L_pe(I_t, Ĩ_t) < L_pe(I_t, I_s)]``.
- L_sm, Eq. (5): edge-aware smoothness of the mean-normalized target disparity, edges from the
  target loss image (Monodepth2/SC-SfMLearner ``get_smooth_loss``: means, not sums, so the
  paper's λ_sm keeps its upstream meaning). ``loss.smoothness: all_depth`` is the official
  code's version instead: the same term on mean-normalized *depth*, summed over the target and
  both references (each with its own image's edges).
- L_total, Eq. (3): ``L_rec + λ_gc L_gc + λ_sm L_sm``.

As upstream (SC-SfMLearner ``compute_photo_and_geometry_loss``), L_rec and L_gc are **summed**
over both references, both directions (tgt←ref with ``ref_T_tgt`` and ref←tgt with
``tgt_T_ref``) and the first ``loss.num_scales`` decoder scales (depth upsampled to full
resolution, nearest). The paper's λ values were tuned on that sum.

Loss images: the callers pass the mapped images as ``uint8 / 255`` in [0, 1].
``loss.image_normalization: unit`` uses them as they are (the SSIM constants are defined for
that range); ``upstream`` first applies the official code's ``Normalize(0.45, 0.225)``
(``(I − 0.45) / 0.225``, range [−2, 2.44]) and every term then sees that image as upstream's
does: L1 clamped to [0, 1] (binding from 0.225, i.e. 57 grey levels, on), SSIM with the same
C1, C2 (so relatively ~20× smaller stabilizers and a luminance term on means of either sign),
smoothness edge weights ``exp(−|∇I| / 0.225)``, the auto-mask and the zero padding of the warp
(0 is grey level 115 there). docs/upstream.md lists every difference from the official loss.

Degenerate terms: upstream returned 0 for a term with fewer than 10,000 valid pixels — an
absolute count that silently drops whole terms at 128×160. Here every term is the masked mean
over whatever valid pixels it has (0 with zero gradient only when none is valid), and a term
whose valid pixels are fewer than ``loss.min_valid_fraction`` of its pixels is *counted* in
``LossTerms.degenerate_terms`` for logging.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from thermodepth.geometry import depth_consistency_warp, pose_vec2mat
from thermodepth.params import ImageNormalization, LossParams
from thermodepth.shapes import check_shape

# SSIM stabilizers for images in [0, 1] (Wang et al. 2004; Monodepth2: (0.01·L)², (0.03·L)², L=1).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2
# Mean normalization of disparity before smoothness (Monodepth2 / SC-SfMLearner epsilon).
DISP_NORM_EPS = 1e-7
# The official code's loss-image Normalize (train.py transform4loss), an ImageNet-style grey
# mean and std applied to the mapped image in [0, 1].
UPSTREAM_LOSS_IMAGE_MEAN = 0.45
UPSTREAM_LOSS_IMAGE_STD = 0.225


def loss_image(img: Tensor, normalization: ImageNormalization) -> Tensor:
    """The image every loss term sees, from a mapped image in [0, 1] (``uint8 / 255``).

    Args:
        img: ``[B, C, H, W]`` mapped image in [0, 1].
        normalization: ``"unit"`` (as given) | ``"upstream"`` (``(img − 0.45) / 0.225``).

    Returns:
        ``[B, C, H, W]``.
    """
    if normalization == "unit":
        return img
    if normalization == "upstream":
        return (img - UPSTREAM_LOSS_IMAGE_MEAN) / UPSTREAM_LOSS_IMAGE_STD
    raise ValueError(f"normalization: expected 'unit' or 'upstream', got {normalization!r}")


def ssim(x: Tensor, y: Tensor) -> Tensor:
    """SSIM index map on 3×3 windows with reflection padding (Monodepth2's ``SSIM``).

    Args:
        x, y: ``[B, C, H, W]`` images (the constants are for [0, 1]; upstream applies them
            unchanged to its normalized images).

    Returns:
        ``[B, C, H, W]`` SSIM (1 where the windows are identical).
    """
    check_shape("x", x, (None, None, None, None))
    check_shape("y", y, tuple(x.shape))
    x = F.pad(x, (1, 1, 1, 1), mode="reflect")
    y = F.pad(y, (1, 1, 1, 1), mode="reflect")
    mu_x, mu_y = F.avg_pool2d(x, 3, 1), F.avg_pool2d(y, 3, 1)
    sigma_x = F.avg_pool2d(x * x, 3, 1) - mu_x**2
    sigma_y = F.avg_pool2d(y * y, 3, 1) - mu_y**2
    sigma_xy = F.avg_pool2d(x * y, 3, 1) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x**2 + mu_y**2 + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def photometric_error(
    tgt_img: Tensor, synth_img: Tensor, params: LossParams, with_ssim: bool | None = None
) -> Tensor:
    """L_pe of Eq. (4) per pixel, averaged over channels.

    Args:
        tgt_img: ``[B, C, H, W]`` target loss image (:func:`loss_image`).
        synth_img: ``[B, C, H, W]`` synthesized (or unwarped reference) image, same units.
        params: uses ``ssim_weight`` (γ) and ``with_ssim``.
        with_ssim: overrides ``params.with_ssim`` when given.

    Returns:
        ``[B, 1, H, W]``.
    """
    check_shape("tgt_img", tgt_img, (None, None, None, None))
    check_shape("synth_img", synth_img, tuple(tgt_img.shape))
    # Upstream clamps to [0, 1]: a no-op for unit images, binding for its normalized ones.
    l1 = (tgt_img - synth_img).abs().clamp(0.0, 1.0)
    if not (params.with_ssim if with_ssim is None else with_ssim):
        return l1.mean(dim=1, keepdim=True)
    dssim = ((1.0 - ssim(tgt_img, synth_img)) / 2.0).clamp(0.0, 1.0)
    err = params.ssim_weight * dssim + (1.0 - params.ssim_weight) * l1
    return err.mean(dim=1, keepdim=True)


def geometry_inconsistency(tgt_depth_in_ref: Tensor, ref_depth_warped: Tensor) -> Tensor:
    """G_diff of Eq. (6), ``|D̃_t − D'_t| / (D̃_t + D'_t)`` clamped to [0, 1].

    Args:
        tgt_depth_in_ref: ``[B, 1, H, W]`` D'_t (positive).
        ref_depth_warped: ``[B, 1, H, W]`` D̃_t (≥ 0; 0 where sampled outside with zero padding).
    """
    check_shape("tgt_depth_in_ref", tgt_depth_in_ref, (None, 1, None, None))
    check_shape("ref_depth_warped", ref_depth_warped, tuple(tgt_depth_in_ref.shape))
    diff = (ref_depth_warped - tgt_depth_in_ref).abs() / (ref_depth_warped + tgt_depth_in_ref)
    return diff.clamp(0.0, 1.0)


def static_mask(pe_warped: Tensor, pe_unwarped: Tensor) -> Tensor:
    """M_sp of Eq. (9): 1 where warping explains the target better than the unwarped reference.

    Args:
        pe_warped: ``[B, 1, H, W]`` L_pe(I_t, Ĩ_t).
        pe_unwarped: ``[B, 1, H, W]`` L_pe(I_t, I_s).

    Returns:
        ``[B, 1, H, W]`` float {0, 1} (no gradient: an Iverson bracket).
    """
    check_shape("pe_warped", pe_warped, (None, 1, None, None))
    check_shape("pe_unwarped", pe_unwarped, tuple(pe_warped.shape))
    return (pe_warped < pe_unwarped).to(pe_warped.dtype).detach()


def smoothness_loss(values: Tensor, img: Tensor) -> Tensor:
    """L_sm of Eq. (5) on a mean-normalized map, edge weights ``exp(−|∇I|)``.

    Args:
        values: ``[B, 1, H, W]`` the map to smooth: disparity (paper, Eq. 5) or depth (the
            official code's ``compute_smooth_loss``), normalized here by its per-image mean.
        img: ``[B, C, H, W]`` loss image (:func:`loss_image`; gradients averaged over channels).

    Returns:
        scalar.
    """
    check_shape("values", values, (None, 1, None, None))
    check_shape("img", img, (values.shape[0], None, values.shape[2], values.shape[3]))
    norm = values / (values.mean(dim=(2, 3), keepdim=True) + DISP_NORM_EPS)
    grad_x = (norm[..., :, :-1] - norm[..., :, 1:]).abs()
    grad_y = (norm[..., :-1, :] - norm[..., 1:, :]).abs()
    grad_img_x = (img[..., :, :-1] - img[..., :, 1:]).abs().mean(dim=1, keepdim=True)
    grad_img_y = (img[..., :-1, :] - img[..., 1:, :]).abs().mean(dim=1, keepdim=True)
    return (grad_x * torch.exp(-grad_img_x)).mean() + (grad_y * torch.exp(-grad_img_y)).mean()


@dataclass(frozen=True)
class PairTerms:
    """Eq. (7) and (9) for one ordered pair at one scale.

    ``reconstruction`` and ``geometric`` are scalars (masked means); ``reconstruction_sum`` and
    ``geometric_sum`` their numerators; ``valid_pixels`` and ``degenerate`` are 0-dim tensors
    (count of pixels in the mean's denominator, detached; denominator below the threshold).
    """

    reconstruction: Tensor
    geometric: Tensor
    valid_pixels: Tensor
    degenerate: Tensor
    reconstruction_sum: Tensor
    geometric_sum: Tensor


def _mean_denominator(count: Tensor) -> Tensor:
    return count.clamp(min=1.0)


def pair_losses(
    tgt_img: Tensor,
    ref_img: Tensor,
    tgt_depth: Tensor,
    ref_depth: Tensor,
    ref_T_tgt: Tensor,
    K: Tensor,
    params: LossParams,
) -> PairTerms:
    """L_rec (Eq. 9) and L_gc (Eq. 7) synthesizing ``tgt`` from ``ref``.

    Args:
        tgt_img, ref_img: ``[B, C, H, W]`` loss images (already through :func:`loss_image`).
        tgt_depth, ref_depth: ``[B, 1, H, W]`` depth at the images' resolution.
        ref_T_tgt: ``[B, 6]`` pose vector.
        K: ``[B, 3, 3]`` intrinsics at the images' resolution.
        params: ``loss`` section.
    """
    check_shape("ref_T_tgt", ref_T_tgt, (tgt_img.shape[0], 6))
    warp = depth_consistency_warp(
        ref_img,
        tgt_depth,
        ref_depth,
        pose_vec2mat(ref_T_tgt),
        K,
        params.padding_mode,
        params.out_of_view,
    )
    assert warp.ref_depth_warped is not None  # ref_depth was given
    g_diff = geometry_inconsistency(warp.tgt_depth_in_ref, warp.ref_depth_warped)
    pe = photometric_error(tgt_img, warp.ref_img_warped, params)
    valid = warp.valid  # V_p
    mask = valid
    if params.with_auto_mask:
        # The unwarped side of M_sp: the same L_pe as the warped side (as_pe), or always with
        # SSIM (upstream's code; differs only when with_ssim is false).
        unwarped_ssim = True if params.static_mask_ssim == "always" else None
        pe_unwarped = photometric_error(tgt_img, ref_img, params, with_ssim=unwarped_ssim)
        mask = valid * static_mask(pe, pe_unwarped)
    if params.with_mask:
        pe = pe * (1.0 - g_diff)  # M_gp = 1 − G_diff; not detached, as upstream
    # Paper Eq. (7), (9): divide by |V_p|. Upstream code divides both by |V_p ∩ M_sp| and also
    # restricts L_gc to M_sp.
    if params.mean_over == "valid_points":
        count = valid.sum()
        gc_sum = (g_diff * valid).sum()
    else:
        count = mask.sum()
        gc_sum = (g_diff * mask).sum()
    rec_sum = (pe * mask).sum()
    denominator = _mean_denominator(count)
    degenerate = count < params.min_valid_fraction * valid.numel()
    return PairTerms(
        rec_sum / denominator, gc_sum / denominator, count.detach(), degenerate, rec_sum, gc_sum
    )


@dataclass(frozen=True)
class LossTerms:
    """Result of :func:`compute_losses`.

    Attributes:
        total: scalar, Eq. (3) — the value to backpropagate.
        photometric: scalar, L_rec summed over pairs and scales.
        geometric: scalar, L_gc summed over pairs and scales.
        smoothness: scalar, L_sm (of the target, or summed over the group: ``loss.smoothness``).
        valid_pixels: pixels in the masked means, summed over all pair terms.
        valid_fraction: ``valid_pixels / (num_terms · B · H · W)``.
        degenerate_terms: pair terms whose valid pixels fell below ``loss.min_valid_fraction``.
        num_terms: pair terms computed (2 directions × references × scales).
    """

    total: Tensor
    photometric: Tensor
    geometric: Tensor
    smoothness: Tensor
    valid_pixels: int
    valid_fraction: float
    degenerate_terms: int
    num_terms: int

    def log_dict(self) -> dict[str, float]:
        """Detached floats for MLflow / progress bars."""
        return {
            "loss": float(self.total.detach()),
            "loss_photometric": float(self.photometric.detach()),
            "loss_geometric": float(self.geometric.detach()),
            "loss_smoothness": float(self.smoothness.detach()),
            "valid_fraction": self.valid_fraction,
            "degenerate_terms": float(self.degenerate_terms),
        }


def _upsample_depths(
    depths: Sequence[Tensor], num_scales: int, size: tuple[int, int]
) -> list[Tensor]:
    """Scales 0..num_scales−1 at full resolution (nearest, as SC-SfMLearner)."""
    return [
        d if tuple(d.shape[-2:]) == size else F.interpolate(d, size=size, mode="nearest")
        for d in depths[:num_scales]
    ]


def compute_losses(
    tgt_img: Tensor,
    ref_imgs: Sequence[Tensor],
    tgt_depths: Sequence[Tensor],
    ref_depths: Sequence[Sequence[Tensor]],
    poses: Sequence[Tensor],
    poses_inv: Sequence[Tensor],
    K: Tensor,
    params: LossParams,
    count_reduce: Callable[[Tensor], Tensor] | None = None,
) -> LossTerms:
    """Total self-supervised loss, Eq. (3), over a target and its references.

    Args:
        tgt_img: ``[B, C, H, W]`` mapped *loss* image of the target in [0, 1] (not the network
            input; mapped uint8 / 255); ``loss.image_normalization`` is applied here.
        ref_imgs: per reference ``[B, C, H, W]``, same form.
        tgt_depths: per decoder scale ``[B, 1, H/2^s, W/2^s]`` depth (1 / disparity); at least
            ``loss.num_scales`` entries, scale 0 at full resolution.
        ref_depths: per reference, per scale, same form.
        poses: per reference ``[B, 6]`` pose vector of ``ref_T_tgt`` (= ``net.pose(tgt, ref)``).
        poses_inv: per reference ``[B, 6]`` of ``tgt_T_ref`` (= ``net.pose(ref, tgt)``).
        K: ``[B, 3, 3]`` intrinsics at full resolution (after augmentation).
        params: ``loss`` section.
        count_reduce: maps the ``[T]`` pixel counts of the T pair terms (this batch's) to the
            denominators of their masked means; None: the counts themselves. Data-parallel
            training passes the mean count over the ranks
            (:func:`thermodepth.training.distributed.mean_over_ranks`), so that the averaged
            gradients are those of one process's masked means over the global batch.

    Example (with :class:`thermodepth.models.GroupPrediction` ``pred``)::

        terms = compute_losses(tgt_img, ref_imgs, pred.tgt_depths, pred.ref_depths,
                               pred.poses, pred.poses_inv, K, params.loss)
        terms.total.backward()
    """
    check_shape("tgt_img", tgt_img, (None, None, None, None))
    b, c, h, w = tgt_img.shape
    n_ref = len(ref_imgs)
    if n_ref == 0:
        raise ValueError("ref_imgs: need at least one reference")
    for name, seq in (("ref_depths", ref_depths), ("poses", poses), ("poses_inv", poses_inv)):
        if len(seq) != n_ref:
            raise ValueError(
                f"{name}: expected {n_ref} entries (one per reference), got {len(seq)}"
            )
    for i in range(n_ref):
        check_shape(f"ref_imgs[{i}]", ref_imgs[i], (b, c, h, w))
        check_shape(f"poses[{i}]", poses[i], (b, 6))
        check_shape(f"poses_inv[{i}]", poses_inv[i], (b, 6))
    for name, depths in [("tgt_depths", tgt_depths)] + [
        (f"ref_depths[{i}]", d) for i, d in enumerate(ref_depths)
    ]:
        if len(depths) < params.num_scales:
            raise ValueError(
                f"{name}: loss.num_scales is {params.num_scales}, got {len(depths)} scales"
            )
        check_shape(f"{name}[0]", depths[0], (b, 1, h, w))
        for s in range(1, params.num_scales):
            check_shape(f"{name}[{s}]", depths[s], (b, 1, None, None))
    check_shape("K", K, (b, 3, 3))

    tgt_img = loss_image(tgt_img, params.image_normalization)
    ref_imgs = [loss_image(r, params.image_normalization) for r in ref_imgs]
    tgt_scaled = _upsample_depths(tgt_depths, params.num_scales, (h, w))
    terms: list[PairTerms] = []
    for ref_img, ref_depth, pose, pose_inv in zip(
        ref_imgs, ref_depths, poses, poses_inv, strict=True
    ):
        ref_scaled = _upsample_depths(ref_depth, params.num_scales, (h, w))
        for d_tgt, d_ref in zip(tgt_scaled, ref_scaled, strict=True):
            terms.append(pair_losses(tgt_img, ref_img, d_tgt, d_ref, pose, K, params))
            terms.append(pair_losses(ref_img, tgt_img, d_ref, d_tgt, pose_inv, K, params))

    counts = torch.stack([t.valid_pixels for t in terms])
    denominators = _mean_denominator(counts if count_reduce is None else count_reduce(counts))
    photometric = (torch.stack([t.reconstruction_sum for t in terms]) / denominators).sum()
    geometric = (torch.stack([t.geometric_sum for t in terms]) / denominators).sum()
    if params.smoothness == "target_disparity":  # paper Eq. (5)
        smoothness = smoothness_loss(1.0 / tgt_depths[0], tgt_img)
    else:  # "all_depth": the official compute_smooth_loss, depth of every frame, summed
        frames = zip(
            [tgt_depths[0], *(d[0] for d in ref_depths)], [tgt_img, *ref_imgs], strict=True
        )
        smoothness = torch.stack([smoothness_loss(d, img) for d, img in frames]).sum()
    total = photometric + params.lambda_gc * geometric + params.lambda_sm * smoothness
    # One device sync for all counts.
    valid_pixels, degenerate = (
        torch.stack(
            [torch.stack([t.valid_pixels, t.degenerate.to(t.valid_pixels.dtype)]) for t in terms]
        )
        .sum(dim=0)
        .tolist()
    )
    return LossTerms(
        total=total,
        photometric=photometric,
        geometric=geometric,
        smoothness=smoothness,
        valid_pixels=round(valid_pixels),
        valid_fraction=valid_pixels / (len(terms) * b * h * w),
        degenerate_terms=round(degenerate),
        num_terms=len(terms),
    )


@dataclass(frozen=True)
class SupervisedTerms:
    """Result of :func:`supervised_loss`.

    Attributes:
        total: scalar, scale-invariant log loss summed over scales.
        valid_pixels: GT pixels used (> 0 and finite), per scale.
        valid_fraction: ``valid_pixels / (B · H · W)``.
        degenerate_terms: scales counted when ``valid_fraction < loss.min_valid_fraction``.
        num_terms: scales used.
    """

    total: Tensor
    valid_pixels: int
    valid_fraction: float
    degenerate_terms: int
    num_terms: int

    def log_dict(self) -> dict[str, float]:
        """Detached floats for MLflow / progress bars."""
        return {
            "loss": float(self.total.detach()),
            "valid_fraction": self.valid_fraction,
            "degenerate_terms": float(self.degenerate_terms),
        }


def scale_invariant_log_loss(pred_depth: Tensor, gt_depth: Tensor, silog_lambda: float) -> Tensor:
    """Eigen et al. (2014) ``mean(d²) − λ·mean(d)²``, ``d = log pred − log gt`` over GT > 0.

    Args:
        pred_depth: ``[B, 1, H, W]`` positive predicted depth.
        gt_depth: ``[B, 1, H, W]`` GT depth, 0 (or non-finite) = no measurement.
        silog_lambda: λ ∈ [0, 1]; 1 = fully scale invariant.

    Returns:
        scalar (0 when no GT pixel is valid).
    """
    check_shape("pred_depth", pred_depth, (None, 1, None, None))
    check_shape("gt_depth", gt_depth, tuple(pred_depth.shape))
    valid = torch.isfinite(gt_depth) & (gt_depth > 0)
    count = valid.sum().clamp(min=1)
    d = torch.where(valid, torch.log(pred_depth) - torch.log(gt_depth.clamp(min=1e-6)), 0.0)
    return (d**2).sum() / count - silog_lambda * (d.sum() / count) ** 2


def supervised_loss(
    pred_depths: Sequence[Tensor], gt_depth: Tensor, params: LossParams
) -> SupervisedTerms:
    """Supervised upper-bound loss (train.mode ``supervised``) over ``loss.num_scales`` scales.

    Args:
        pred_depths: per scale ``[B, 1, H/2^s, W/2^s]`` predicted depth, scale 0 at full res.
        gt_depth: ``[B, 1, H, W]`` GT z-depth in metres, 0 = no measurement.
        params: uses ``num_scales``, ``silog_lambda``, ``min_valid_fraction``.
    """
    check_shape("gt_depth", gt_depth, (None, 1, None, None))
    b, _, h, w = gt_depth.shape
    if len(pred_depths) < params.num_scales:
        raise ValueError(
            f"pred_depths: loss.num_scales is {params.num_scales}, got {len(pred_depths)} scales"
        )
    check_shape("pred_depths[0]", pred_depths[0], (b, 1, h, w))
    scaled = _upsample_depths(pred_depths, params.num_scales, (h, w))
    total = torch.stack(
        [scale_invariant_log_loss(d, gt_depth, params.silog_lambda) for d in scaled]
    ).sum()
    valid_pixels = int((torch.isfinite(gt_depth) & (gt_depth > 0)).sum())
    fraction = valid_pixels / (b * h * w)
    degenerate = len(scaled) if fraction < params.min_valid_fraction else 0
    return SupervisedTerms(total, valid_pixels, fraction, degenerate, len(scaled))
