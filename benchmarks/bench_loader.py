"""Training data loader: samples/s vs. what a train step consumes, per loss-image order.

Four numbers, measured in one run, single-threaded (shared 2-core machines):

- ``loader (cache)``: samples/s of :class:`thermodepth.training.dataset.GroupDataset` under
  ``train.loss_image_order: map_then_augment``, reading the mapped loss images from the mapping
  cache (the default), in-process (``num_workers 0``);
- ``loader (full frame, on the fly)``: the same order with the full processed group mapped per
  sample (``mapping.method`` on the raw group, TCTR + CLAHE): what the cache saves;
- ``loader (augment_then_map)``: upstream's order, the augmented raw group (training size)
  mapped per sample with the map stage's function
  (:class:`~thermodepth.mapping.GroupMapping`);
- ``train step``: samples/s one :func:`thermodepth.training.loop.train_step` consumes (batch
  ``train.batch_size`` at ``train.height × train.width``, forward + backward + Adam).

Target: each order's loader ≥ 5× the consumption, so data loading is never the bottleneck
in-process.
Data: ``--processed``/``--cache`` (default ``data/processed`` and ``data/mapped/indoor`` if the
pipeline has run), else a temporary dataset of random raw-looking 256×320 frames.

Usage: ``python benchmarks/bench_loader.py [--samples 64] [--steps 3] [--repeats 5]
[--params params.yaml]`` (e.g. a file made by ``tools/apply_profile.py profiles/paper.yaml``).
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import torch

from thermodepth.data import layout
from thermodepth.mapcache import open_cache, write_cache
from thermodepth.mapping import GroupMapping
from thermodepth.params import Params, load_params
from thermodepth.training.dataset import Augmentation, GroupDataset, processed_sequences
from thermodepth.training.loop import train_step


def _fake_processed(root: Path, scene: str, frames: int, h: int, w: int) -> Path:
    """Two training and one validation sequence of raw-looking frames (gradient + noise)."""
    rng = np.random.default_rng(0)
    K = np.array([[w * 0.8, 0, (w - 1) / 2], [0, w * 0.8, (h - 1) / 2], [0, 0, 1]])
    names = {"train": [f"{scene}_bench{i}" for i in range(2)], "val": [f"{scene}_benchval"]}
    yy, xx = np.mgrid[0:h, 0:w]
    for split, seqs in names.items():
        (root / f"{split}_{scene}.txt").parent.mkdir(parents=True, exist_ok=True)
        (root / f"{split}_{scene}.txt").write_text("\n".join(seqs) + "\n")
        for name in seqs:
            seq = root / name
            (seq / layout.PROC_THERMAL_DIR).mkdir(parents=True)
            (seq / layout.PROC_DEPTH_DIR).mkdir(parents=True)
            for i in range(frames):
                base = 8000 + 300 * np.sin(xx / 9.0 + i / 5) + 4 * yy + rng.normal(0, 15, (h, w))
                hot = (xx - 40 - 3 * i) ** 2 + (yy - h / 2) ** 2 < 200  # a hot object moving by
                raw = np.clip(base + 3000 * hot, 0, layout.RAW_MAX - 1).astype(np.uint16)
                stem = layout.frame_name(i + 1)
                cv2.imwrite(str(seq / layout.PROC_THERMAL_DIR / f"{stem}.png"), raw)
                depth = np.full((h, w), 3.0, np.float32)
                np.save(seq / layout.PROC_DEPTH_DIR / f"{stem}.npy", depth)
            poses = np.tile(np.hstack([np.eye(3), np.zeros((3, 1))]).reshape(1, 12), (frames, 1))
            poses[:, 11] = 0.1 * np.arange(frames)
            np.savetxt(seq / layout.PROC_POSES, poses)
            np.savetxt(seq / layout.PROC_CAM, K)
    return root


def _rates(datasets: list[GroupDataset], samples: int, repeats: int) -> list[float]:
    """Samples/s of each dataset over the keys ``(0, 0..samples−1)``: the best of ``repeats``
    passes, the variants interleaved so that load from other processes hits them alike (the
    first pass also warms the page cache for all)."""
    best = [0.0] * len(datasets)
    for _ in range(repeats):
        for k, dataset in enumerate(datasets):
            start = time.perf_counter()
            for i in range(samples):
                dataset[(0, i % len(dataset))]
            best[k] = max(best[k], samples / (time.perf_counter() - start))
    return best


def _step_rate(dataset: GroupDataset, params: Params, steps: int) -> float:
    """Samples/s consumed by train_step (median step time, after one warm-up step)."""
    from thermodepth.models import DepthPoseNet

    torch.manual_seed(0)
    model = DepthPoseNet(params.model).train()
    opt = torch.optim.Adam(model.parameters(), lr=params.train.lr)
    bs = params.train.batch_size
    batch = torch.utils.data.default_collate([dataset[(0, i % len(dataset))] for i in range(bs)])
    times = []
    for _ in range(steps + 1):
        start = time.perf_counter()
        train_step(model, opt, batch, params)
        times.append(time.perf_counter() - start)
    return bs / float(np.median(times[1:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--processed", type=Path, default=Path("data/processed"))
    parser.add_argument("--cache", type=Path, default=Path("data/mapped/indoor"))
    parser.add_argument("--scene", default="indoor")
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    params = load_params(args.params)
    mp = params.mapping
    with tempfile.TemporaryDirectory() as tmp:
        processed, cache_dir = args.processed, args.cache
        if not (cache_dir / "manifest.json").is_file():
            processed = _fake_processed(Path(tmp) / "processed", args.scene, 24, 256, 320)
            cache_dir = Path(tmp) / "mapped"
            write_cache(processed, cache_dir, args.scene, dataclasses.replace(mp, workers=1))
            source = "temporary random 256x320 frames"
        else:
            source = f"{processed} + {cache_dir}"
        cache = open_cache(cache_dir)
        seqs = processed_sequences(processed, cache.sequences_in("train"))
        tp = params.train
        aug = Augmentation(tp.height, tp.width, tp.flip, tp.max_scale_crop)
        mapping = GroupMapping.from_params(mp, args.scene)

        def make(
            order: str = "map_then_augment", mapper: GroupMapping | None = None
        ) -> GroupDataset:
            return GroupDataset(
                seqs, cache, aug, params.model.input_mean, params.model.input_std,
                params.model.input_normalization, params.model.input_units,
                seed=0, loss_image_order=order, mapper=mapper,  # type: ignore[arg-type]
            )  # fmt: skip

        variants = [make(), make(mapper=mapping), make("augment_then_map", mapping)]
        cached, fly, after = _rates(variants, args.samples, args.repeats)
        step = _step_rate(make(), params, args.steps)
        processed_size = "x".join(map(str, cache.groups(seqs[0].name).shape[2:]))
    print(f"data: {source}; {len(seqs)} training sequences; {args.threads} thread(s)")
    print(
        f"processed {processed_size}, train resolution {tp.height}x{tp.width}, "
        f"batch {tp.batch_size}, method {mp.method}"
    )
    print(f"train step consumes              {step:8.2f} samples/s")
    for name, rate in (
        ("cache", cached), ("full frame, on the fly", fly), ("augment_then_map", after)
    ):  # fmt: skip
        print(f"loader ({name + ')':24s} {rate:8.1f} samples/s  ({rate / cached:4.2f}x cache)")
    for name, rate in (("map_then_augment", cached), ("augment_then_map", after)):
        verdict = "OK" if rate / step >= 5 else "BELOW TARGET"
        print(f"loader / consumption, {name:16s} {rate / step:8.1f}x  (target >= 5x: {verdict})")


if __name__ == "__main__":
    main()
