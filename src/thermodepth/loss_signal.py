"""What the photometric loss tells the networks, per mapping: a diagnostic of the loss images.

``python tools/loss_signal.py --scene outdoor`` (docs/mapping.md "Which mapping gives the better
training signal"). For every ``stride``-th group of a split, at the training resolution and with
the training's own loss images (:class:`~thermodepth.training.dataset.GroupDataset` with the
augmentation off, ``train.loss_image_order``, each method as its mapper) and its own loss
(:func:`~thermodepth.losses.pair_losses`' L_rec: SSIM + L1, the static-pixel mask, M_gp, the
``loss`` section as configured), the target is synthesized from each reference with the GT
rotation and a depth ``D_α = P^(1−α) · G^α`` between the layout prior ``P`` (the per-row median
of the training split's GT, :func:`~thermodepth.metrics.layout_prior`, median-scaled to the
frame's GT like the depth baseline) and the GT depth ``G`` (``α = 0``: what the network starts
near; ``α = 1``: the truth). The same ``D_α`` is used for the references. Measured:

* ``translation_cosine[α]``: the GT step turned by ``±turn_deg`` about the camera's x and y axes
  (4 turns); the cosine between the part of ``−∂L_rec/∂t`` orthogonal to ``t`` and the direction
  back to the GT step (1: the gradient turns the translation straight back; 0: it says nothing
  about the direction). Mean over turns, references and groups.
* ``depth_agreement[α]`` (``α < 1``): over the target pixels with GT whose ``|log(G / D_α)|``
  exceeds :data:`MIN_LOG_ERROR`, the ``|g|``-weighted share whose ``−∂L_rec/∂log D`` points
  towards ``G`` (0.5: no information; 1: every pixel is pulled the right way).
* ``prior_over_gt``: ``L_rec(D_0) / L_rec(D_1)`` at the GT pose: how much worse the loss finds the
  prior than the truth (1: it cannot tell them apart).

Pixels without valid GT (``eval.min_depth < G < eval.max_depth``; e.g. the sky) take ``P`` in
every ``D_α`` and are left out of ``depth_agreement``. No network is involved: the numbers
describe the loss images and the data, before any training.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
import torch

from thermodepth.data.processed import ProcessedSequence
from thermodepth.geometry import mat2pose_vec
from thermodepth.losses import loss_image, pair_losses
from thermodepth.mapcache import MappingCache
from thermodepth.mapping import METHODS, GroupMapping, MappingMethod
from thermodepth.measured_groups import measured_groups, median_scaled_frames
from thermodepth.params import Params
from thermodepth.training.dataset import GroupDataset

ALPHAS: tuple[float, ...] = (0.0, 0.5, 1.0)
MIN_LOG_ERROR = 0.1  # |log(G / D)| below this: the pixel's depth is counted as already right
DIRECTION_EPS = 1e-9  # relative size below which a vector part counts as zero
TURN_AXES: tuple[tuple[float, float, float], ...] = ((0.0, 1.0, 0.0), (1.0, 0.0, 0.0))


@dataclass
class MethodSignal:
    """Sums of one method's measures over the groups (means via :meth:`summary`)."""

    groups: int = 0
    cosine: dict[float, list[float]] = field(default_factory=dict)
    agreement: dict[float, list[float]] = field(default_factory=dict)
    ratio: list[float] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-ready means (keys of the α tables: ``"0"``, ``"0.5"``, ``"1"``)."""
        return {
            "groups": self.groups,
            "translation_cosine": {_key(a): float(np.mean(v)) for a, v in self.cosine.items()},
            "depth_agreement": {_key(a): float(np.mean(v)) for a, v in self.agreement.items()},
            "prior_over_gt": float(np.mean(self.ratio)),
        }


def _key(alpha: float) -> str:
    return f"{alpha:g}"


def rotation_about(axis: Sequence[float], angle: float) -> np.ndarray:
    """``[3, 3]`` rotation by ``angle`` (radians) about the unit ``axis`` (Rodrigues)."""
    k = np.asarray(axis, dtype=np.float64)
    k = k / np.linalg.norm(k)
    cross = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + np.sin(angle) * cross + (1.0 - np.cos(angle)) * cross @ cross


def direction_cosine(grad: np.ndarray, t: np.ndarray, t_gt: np.ndarray) -> float:
    """Cosine between the parts of ``−grad`` and ``t_gt − t`` orthogonal to ``t`` (``[3]`` each).

    Only the direction of the translation is judged: the component along ``t`` (its length) is
    removed from both. 0 when either part vanishes (relative to its whole vector).
    """
    u = t / np.linalg.norm(t)
    a = -grad - u * (-grad @ u)
    b = (t_gt - t) - u * ((t_gt - t) @ u)
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    # an orthogonal part at round-off level of the whole vector is no direction at all
    if na <= DIRECTION_EPS * np.linalg.norm(grad) or nb <= DIRECTION_EPS * np.linalg.norm(t_gt - t):
        return 0.0
    return float(a @ b / (na * nb))


def gradient_agreement(grad: np.ndarray, log_error: np.ndarray, mask: np.ndarray) -> float | None:
    """``|grad|``-weighted share of ``mask`` whose ``−grad`` has the sign of ``log_error``.

    Args:
        grad: ``[H, W]`` ``∂L/∂log D``.
        log_error: ``[H, W]`` ``log(G / D)`` (positive: the depth should grow).
        mask: ``[H, W]`` bool, the pixels judged.

    Returns:
        the share in [0, 1], or None when the masked gradient is all zero.
    """
    weight = np.abs(grad)[mask]
    total = weight.sum()
    if total <= 0:
        return None
    right = np.sign(-grad[mask]) == np.sign(log_error[mask])
    return float(weight[right].sum() / total)


def blend_depth(prior: np.ndarray, gt: np.ndarray, valid: np.ndarray, alpha: float) -> np.ndarray:
    """``P^(1−α) G^α`` on ``valid`` pixels, ``P`` elsewhere (``[..., H, W]``, positive ``P``)."""
    out = prior.astype(np.float64).copy()
    out[valid] = prior[valid] ** (1.0 - alpha) * gt[valid] ** alpha
    return out


def _reconstruction(
    images: torch.Tensor,
    depths: torch.Tensor,
    ref: int,
    pose: torch.Tensor,
    K: torch.Tensor,
    params: Params,
) -> torch.Tensor:
    """L_rec of synthesizing the target (middle frame) from frame ``ref``; ``[L, 1, h, w]``."""
    mid = images.shape[0] // 2
    terms = pair_losses(
        images[mid : mid + 1],
        images[ref : ref + 1],
        depths[mid : mid + 1],
        depths[ref : ref + 1],
        pose[None],
        K[None],
        params.loss,
    )
    return terms.reconstruction


def measure_group(
    images: torch.Tensor,
    gt: np.ndarray,
    prior: np.ndarray,
    ref_T_tgt: Sequence[np.ndarray],
    K: torch.Tensor,
    params: Params,
    valid_range: tuple[float, float],
    turn_deg: float,
) -> tuple[dict[float, float], dict[float, float | None], float]:
    """The measures of one group (module doc).

    Args:
        images: float32 ``[L, 1, h, w]`` loss images (mapped / 255) of the group, target in the
            middle.
        gt: ``[L, h, w]`` GT depth of every frame of the group (0: none).
        prior: ``[h, w]`` layout prior at this size (not yet scaled).
        ref_T_tgt: ``L`` GT ``[4, 4]`` transforms (the target's own entry is ignored).
        K: ``[3, 3]`` intrinsics at ``h × w``.
        params: ``loss`` is used.
        valid_range: ``(min, max)`` of the GT counted as measured.
        turn_deg: how far the GT step is turned (degrees).

    Returns:
        translation cosine per α, depth agreement per α < 1 (None where undefined), and
        ``prior_over_gt``.
    """
    lo, hi = valid_range
    valid = (gt > lo) & (gt < hi)
    mid = images.shape[0] // 2
    refs = [i for i in range(images.shape[0]) if i != mid]
    priors = median_scaled_frames(np.broadcast_to(prior, gt.shape), gt, valid)
    img = loss_image(images, params.loss.image_normalization)
    # the GT pose vector of each reference
    pose_vecs = {
        r: mat2pose_vec(torch.as_tensor(np.asarray(ref_T_tgt[r], dtype=np.float32))[None])[0]
        for r in refs
    }
    cosine: dict[float, float] = {}
    agreement: dict[float, float | None] = {}
    rec_at: dict[float, float] = {}
    for alpha in ALPHAS:
        depth = blend_depth(priors, gt, valid, alpha)
        log_d = torch.tensor(np.log(depth), dtype=torch.float32)[:, None].requires_grad_(True)
        cos: list[float] = []
        rec = torch.zeros(())
        for r in refs:
            pose = pose_vecs[r]
            rec = rec + _reconstruction(img, log_d.exp(), r, pose, K, params)
            t_gt = pose[:3].double().numpy()
            for axis in TURN_AXES:
                for sign in (1.0, -1.0):
                    turned = rotation_about(axis, np.radians(sign * turn_deg)) @ t_gt
                    t = torch.tensor(turned, dtype=torch.float32, requires_grad=True)
                    loss = _reconstruction(
                        img, log_d.detach().exp(), r, torch.cat([t, pose[3:]]), K, params
                    )
                    (g,) = torch.autograd.grad(loss, t)
                    cos.append(direction_cosine(g.double().numpy(), turned, t_gt))
        cosine[alpha] = float(np.mean(cos))
        rec_at[alpha] = float(rec.detach())
        if alpha < 1.0:
            (g_depth,) = torch.autograd.grad(rec, log_d)
            log_error = np.log(np.where(valid[mid], gt[mid], 1.0)) - np.log(depth[mid])
            judged = valid[mid] & (np.abs(log_error) > MIN_LOG_ERROR)
            agreement[alpha] = gradient_agreement(g_depth[mid, 0].numpy(), log_error, judged)
    if rec_at[1.0] > 0:
        ratio = rec_at[ALPHAS[0]] / rec_at[1.0]
    else:  # no error left at the truth: the prior's error is all the difference (none: 1)
        ratio = 1.0 if rec_at[ALPHAS[0]] == 0 else float("inf")
    return cosine, agreement, ratio


def measure_loss_signal(
    sequences: Sequence[ProcessedSequence],
    cache: MappingCache,
    prior: np.ndarray,
    params: Params,
    scene: str,
    methods: Sequence[str] = ("raw", "tctr", "tctr_lde"),
    stride: int = 4,
    turn_deg: float = 5.0,
) -> dict[str, dict[str, Any]]:
    """The measures of the module doc for each mapping method, over every ``stride``-th group.

    Args:
        sequences: the sequences measured (GT depth and poses needed), each in ``cache``.
        cache: the map stage's cache of the scene (its groups and index; the images come from
            each method's own mapping).
        prior: the layout prior ``[H, W]`` at the processed size.
        params: the run's params (``train`` size and loss-image order, ``mapping``, ``loss``,
            ``eval`` caps).
        scene: ``indoor`` | ``outdoor`` (the CLAHE clip limit).
        methods: mapping methods (:data:`thermodepth.mapping.METHODS`).
        stride: every ``stride``-th group of each sequence.
        turn_deg: how far the GT step is turned, degrees.

    Returns:
        ``{method: MethodSignal.summary()}``.
    """
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ValueError(f"unknown mapping method {unknown[0]!r} (known: {', '.join(METHODS)})")
    if not 0 < turn_deg < 90:
        raise ValueError(f"need 0 < turn_deg < 90, got {turn_deg}")
    valid_range = (params.eval.min_depth, params.eval.max_depth[scene])
    mappers = {
        m: GroupMapping.from_params(
            dataclasses.replace(params.mapping, method=cast(MappingMethod, m)), scene
        )
        for m in methods
    }
    datasets = {
        (s.name, m): GroupDataset.from_params([s], cache, params, scene, False, mappers[m])
        for s in sequences
        for m in methods
    }
    signals = {m: MethodSignal() for m in methods}
    for group in measured_groups(sequences, cache, prior, params, stride, f"loss signal {scene}"):
        for method, signal in signals.items():
            sample = datasets[group.sequence.name, method][(0, group.group)]
            images, K = sample["images"], sample["K"]
            assert isinstance(images, torch.Tensor) and isinstance(K, torch.Tensor)
            cosine, agreement, ratio = measure_group(
                images, group.gt, group.prior, list(group.ref_T_tgt), K, params, valid_range,
                turn_deg,
            )  # fmt: skip
            signal.groups += 1
            for a, c in cosine.items():
                signal.cosine.setdefault(a, []).append(c)
            for a, v in agreement.items():
                if v is not None:
                    signal.agreement.setdefault(a, []).append(v)
            signal.ratio.append(ratio)
    return {m: s.summary() for m, s in signals.items()}


def signal_table(results: dict[str, dict[str, Any]], scene: str) -> str:
    """Markdown table of :func:`measure_loss_signal`'s result."""
    head = (
        "| scene | method | groups | translation cosine, α = 0 / 0.5 / 1 | depth agreement, "
        "α = 0 / 0.5 | L_rec(prior) / L_rec(GT) |\n|---|---|---|---|---|---|\n"
    )
    lines = []
    for method, r in results.items():
        cos = " / ".join(f"{r['translation_cosine'][_key(a)]:.3f}" for a in ALPHAS)
        agree = " / ".join(
            f"{r['depth_agreement'][_key(a)]:.3f}" if _key(a) in r["depth_agreement"] else "–"
            for a in ALPHAS[:-1]
        )
        lines.append(
            f"| {scene} | `{method}` | {r['groups']} | {cos} | {agree} | {r['prior_over_gt']:.3f} |"
        )
    return head + "\n".join(lines) + "\n"
