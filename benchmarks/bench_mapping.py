"""Benchmark of the group mapping (paper Sec. IV) against an upstream-style reference.

``python benchmarks/bench_mapping.py [--repeats N]``

Times, in one process and single-threaded (``cv2.setNumThreads(1)``), on one group of
3×256×320 uint16 raw frames with realistic statistics (near-ambient texture, a hot object with a
wide halo, a cold window, temporal and fixed-pattern noise):

1. the upstream algorithm (ThermalMonoDepth ``TensorThermalRearrange``): per frame, one boolean
   mask per bin over the full image, accumulating per-pixel scale and offset maps
   ``[n_bins, H, W]``, then truncation to 8 bits and CLAHE — O(n_bins × pixels); timed as
   upstream runs it (``reference``: PyTorch CPU tensors, ``torch.set_num_threads(1)``) and as a
   NumPy transliteration (``ref-numpy``), to separate the algorithm from the framework;
2. ``map_group``: ours (lookup table over the group's levels straight to 8 bits, then CLAHE);
3. ``clahe``: CLAHE alone on the already-mapped 8-bit frames.

for ``n_bins`` 20, 30, 40, and prints the ratios. Target at ``n_bins`` 30: reference / ours ≥ 20
and ours / clahe ≤ 2 (everything but CLAHE together costs no more than CLAHE itself).
Times are the best of interleaved repeats (the minimum is the least disturbed by other jobs on
a shared machine; every method gets the same chances).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from functools import partial

import cv2
import numpy as np
import torch

from thermodepth.mapping import map_group, rearrange_group_uint8

K, H, W = 3, 256, 320
CLIP_LIMIT, TILE_GRID = 2.0, 8


def realistic_group(seed: int = 0) -> np.ndarray:
    """uint16 ``[3, H, W]``: ~300 K ambient at ~7500 counts, textures of a few counts, a hot
    lamp (+4000 counts) with a halo spreading few samples over a wide range, a cold window,
    fixed-pattern noise, temporal noise; the camera pans 6 px per frame."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0 : W + 12 * K].astype(np.float64)
    scene = 7500 + 25 * np.sin(xx / 17.0) * np.cos(yy / 23.0) + 8 * np.sin(xx / 3.1 + yy / 4.3)
    scene += 40 * (yy > 180)  # floor slightly warmer
    r2 = (xx - 120) ** 2 + (yy - 70) ** 2
    scene += 4000 * np.exp(-r2 / 60.0) + 900 * np.exp(-r2 / 2500.0)  # lamp and its halo
    scene[20:90, 230:300] -= 600  # cold window
    fpn = rng.normal(0, 2.0, (H, W))
    frames = [scene[:, 6 * k : 6 * k + W] + fpn + rng.normal(0, 3.0, (H, W)) for k in range(K)]
    return np.clip(np.rint(frames), 0, 2**14 - 1).astype(np.uint16)


def reference_upstream(frames: np.ndarray, n_bins: int, clahe: cv2.CLAHE) -> np.ndarray:
    """Upstream ``TensorThermalRearrange`` in NumPy float32 (bin masks, per-frame empty skip)."""
    group = frames.astype(np.float32)
    t_min, t_max = group.min(), group.max()
    hist, _ = np.histogram(group, bins=n_bins, range=(t_min, t_max))
    itv = (t_max - t_min) / n_bins
    total = hist.sum()
    out = []
    for im in group:
        mul = np.zeros((n_bins, *im.shape), dtype=np.float32)
        sub = np.zeros((n_bins, *im.shape), dtype=np.float32)
        new_min = np.float32(0.0)
        for i in range(n_bins):
            mask = (im > t_min + itv * i) & (im <= t_min + itv * (i + 1))
            if not mask.any():
                continue
            new_itv = np.float32(hist[i] / total)
            mul[i] = mask * (new_itv / itv)
            sub[i] = mask * (new_itv / itv * -(t_min + itv * i) + new_min)
            new_min += new_itv
        mapped = mul.sum(axis=0) * im + sub.sum(axis=0)
        out.append(clahe.apply((mapped * 255).astype(np.uint8)))
    return np.stack(out)


def reference_upstream_torch(frames: np.ndarray, n_bins: int, clahe: cv2.CLAHE) -> np.ndarray:
    """Upstream ``TensorThermalRearrange.__call__`` as published (torch tensors, CHW frames)."""
    images = [torch.from_numpy(im[None].astype(np.float32)) for im in frames]
    tmp_img = torch.cat(images, dim=0)
    hist = torch.histc(tmp_img, bins=n_bins)
    imgs_max, imgs_min = tmp_img.max(), tmp_img.min()
    itv = (imgs_max - imgs_min) / n_bins
    total_num = hist.sum()
    out = []
    for im in images:
        _, h, w = im.shape
        mul_mask_ = torch.zeros((n_bins, h, w))
        sub_mask_ = torch.zeros((n_bins, h, w))
        subhist_new_min = imgs_min.clone() * 0  # upstream's input starts at 0 (local window)
        for x in range(n_bins):
            subhist = (im > imgs_min + itv * x) & (im <= imgs_min + itv * (x + 1))
            if subhist.sum() == 0:
                continue
            subhist_new_itv = hist[x] / total_num
            mul_mask_[x, ...] = subhist * (subhist_new_itv / itv)
            sub_mask_[x, ...] = subhist * (
                subhist_new_itv / itv * -(imgs_min + itv * x) + subhist_new_min
            )
            subhist_new_min += subhist_new_itv
        mul_mask = mul_mask_.sum(dim=0, keepdim=True)
        sub_mask = sub_mask_.sum(dim=0, keepdim=True)
        im_ = mul_mask * im + sub_mask
        out.append(clahe.apply((im_.squeeze() * 255).numpy().astype(np.uint8)))
    return np.stack(out)


def _clahe_each(clahe: cv2.CLAHE, frames: np.ndarray) -> list[np.ndarray]:
    return [clahe.apply(im) for im in frames]


def _best_times(fns: dict[str, Callable[[], object]], repeats: int) -> dict[str, float]:
    """Best (minimum) seconds per call of each function, measured interleaved."""
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for fn in fns.values():
        fn()  # warm-up
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - start)
    return {name: min(s) for name, s in samples.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=100)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    frames = realistic_group()
    clahe = cv2.createCLAHE(clipLimit=CLIP_LIMIT, tileGridSize=(TILE_GRID, TILE_GRID))
    print(f"group {K}x{H}x{W} uint16, raw range [{frames.min()}, {frames.max()}], single thread")
    print(f"{'n_bins':>6} {'reference':>10} {'ref-numpy':>10} {'map_group':>10} {'tctr only':>10}"
          f" {'clahe':>8} {'ref/ours':>9} {'ref-np/ours':>12} {'ours/clahe':>11}")  # fmt: skip
    ratios = {}
    for n_bins in (20, 30, 40):
        mapped = rearrange_group_uint8(frames, n_bins)
        # The references are timed apart: their [n_bins, H, W] temporaries flush the CPU caches,
        # which would slow whatever ran next (in the map stage a group arrives fresh from the PNG
        # decoder, i.e. cache-warm).
        t = _best_times(
            {
                "reference": partial(reference_upstream_torch, frames, n_bins, clahe),
                "ref-numpy": partial(reference_upstream, frames, n_bins, clahe),
            },
            max(3, args.repeats // 5),
        )
        t |= _best_times(
            {
                "ours": partial(map_group, frames, n_bins, CLIP_LIMIT, TILE_GRID),
                "tctr": partial(rearrange_group_uint8, frames, n_bins),
                "clahe": partial(_clahe_each, clahe, mapped),
            },
            args.repeats,
        )
        ratios[n_bins] = (t["reference"] / t["ours"], t["ours"] / t["clahe"])
        print(f"{n_bins:>6} {t['reference'] * 1e3:>8.2f}ms {t['ref-numpy'] * 1e3:>8.2f}ms"
              f" {t['ours'] * 1e3:>8.2f}ms {t['tctr'] * 1e3:>8.2f}ms {t['clahe'] * 1e3:>6.2f}ms"
              f" {ratios[n_bins][0]:>8.1f}x {t['ref-numpy'] / t['ours']:>11.1f}x"
              f" {ratios[n_bins][1]:>10.2f}x")  # fmt: skip
    speedup, overhead = ratios[30]
    verdict = "met" if speedup >= 20 and overhead <= 2 else "NOT met"
    print(f"target at n_bins 30 (ref/ours >= 20, ours/clahe <= 2): {verdict}")


if __name__ == "__main__":
    main()
