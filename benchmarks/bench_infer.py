"""Depth inference per frame on the CPU: eager PyTorch vs ONNX Runtime and the steps tried on top.

What is timed is the whole per-frame pipeline of ``thermodepth infer`` without the display
mapping: one raw uint16 frame ``[1, H, W]`` at the network's resolution → input normalization →
depth network → depth ``[1, H, W]`` (batch 1, the robot case). Variants:

* ``eager``: today's path (numpy :func:`~thermodepth.data.preprocess.raw_to_input`, then
  :func:`~thermodepth.predict.depth_from_inputs`, all four decoder scales as the model returns);
* ``eager channels-last``: the same with the model and input in ``torch.channels_last``;
* ``onnx <level>``: the exported graph (:mod:`thermodepth.export`, normalization inside) under
  ONNX Runtime graph optimization ``disable`` / ``basic`` / ``extended`` / ``all`` (default);
* ``onnx int8``: static int8 quantization of the graph's convolutions (QDQ, per-channel weights,
  activations calibrated on ``--calibration-frames`` frames of the training split when
  ``--processed`` is given, else on synthetic frames), optimization ``all``.

Each variant runs ``--seconds`` of frames after warm-up at each size and thread count (intra-op
threads: ``torch.set_num_threads`` / ``SessionOptions.intra_op_num_threads``); the median frame
time is reported with frames/s and the ratio to ``eager`` of the same size and threads, all
measured in this one run. The 1-minute load average is printed: on a shared machine the
absolute numbers move with the load, the ratios much less.

``--accuracy`` (needs ``--processed``): mean AbsRel per Table-I test group of eager, ONNX and
int8 on up to ``--accuracy-frames`` frames per group, at the checkpoint's resolution (or
``--accuracy-size``, which also sets the size of the int8 calibration frames), scored by
:func:`thermodepth.metrics.depth_errors` as the eval stage does.

Usage::

    python benchmarks/bench_infer.py --checkpoint checkpoints/indoor/best_depth.pt \\
        --processed data/processed [--seconds 3] [--accuracy]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from thermodepth.data.preprocess import raw_to_input, resize_thermal
from thermodepth.engines import session_options
from thermodepth.export import INPUT_NAME, build_onnx, calibration_frames, quantize_int8
from thermodepth.models import DepthPoseNet
from thermodepth.params import Params, load_params
from thermodepth.predict import depth_from_inputs

LEVELS = ("disable", "basic", "extended", "all")


def load_network(checkpoint: Path | None) -> tuple[DepthPoseNet, Params]:
    """The checkpoint's network, or a freshly initialized one with params.yaml's settings."""
    if checkpoint is not None:
        from thermodepth.checkpoint import load_model

        return load_model(checkpoint, torch.device("cpu"))
    params = load_params()
    params = dataclasses.replace(
        params, model=dataclasses.replace(params.model, pretrained_weights=None)
    )
    torch.manual_seed(0)
    return DepthPoseNet(params.model, load_pretrained=False).eval(), params


def bench_frames(
    processed: Path | None, scene: str, count: int, size: tuple[int, int]
) -> np.ndarray:
    """Training-split frames (:func:`~thermodepth.export.calibration_frames`), or random ones
    in the synthetic sensor's range when no processed dataset is given."""
    if processed is None:
        rng = np.random.default_rng(0)
        return rng.integers(6000, 9000, (count, *size)).astype(np.uint16)
    return calibration_frames(processed, scene, count, size)


def time_variant(
    run: Callable[[np.ndarray], np.ndarray], frames: np.ndarray, seconds: float
) -> float:
    """Median seconds per frame over ``seconds`` of frames (after two warm-up frames)."""
    for f in frames[:2]:
        run(f[None])
    times: list[float] = []
    start = time.perf_counter()
    k = 0
    while time.perf_counter() - start < seconds or len(times) < 5:
        f = frames[k % len(frames)][None]
        tick = time.perf_counter()
        run(f)
        times.append(time.perf_counter() - tick)
        k += 1
    return statistics.median(times)


def set_memory_format(model: DepthPoseNet, fmt: torch.memory_format) -> DepthPoseNet:
    """``model.to(memory_format=fmt)`` for its 4-D weights (what Module.to does, typed)."""
    for tensor in [*model.parameters(), *model.buffers()]:
        if tensor.dim() == 4:
            tensor.data = tensor.data.contiguous(memory_format=fmt)
    return model


def eager_runner(
    model: DepthPoseNet, params: Params, channels_last: bool
) -> Callable[[np.ndarray], np.ndarray]:
    m = params.model
    net = set_memory_format(
        model, torch.channels_last if channels_last else torch.contiguous_format
    )

    def run(raw: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(
            raw_to_input(raw, m.input_mean, m.input_std, m.input_normalization, m.input_units)
        )
        x = x[:, None]
        if channels_last:
            x = x.contiguous(memory_format=torch.channels_last)
        return depth_from_inputs(net, x)[:, 0].numpy()

    return run


def onnx_runner(model: bytes, threads: int, level: str) -> Callable[[np.ndarray], np.ndarray]:
    import onnxruntime as ort

    session = ort.InferenceSession(
        model, session_options(threads, level), providers=["CPUExecutionProvider"]
    )

    def run(raw: np.ndarray) -> np.ndarray:
        return session.run(None, {INPUT_NAME: raw})[0]

    return run


def accuracy(
    model: DepthPoseNet,
    params: Params,
    variants: dict[str, bytes],
    processed: Path,
    scene: str,
    limit: int,
    size: tuple[int, int],
) -> None:
    """Mean AbsRel per test group: eager vs each ONNX variant, on the same frames, every
    network run at ``size`` (the fully convolutional network runs at any multiple of 8)."""
    from thermodepth.data.layout import read_split
    from thermodepth.data.processed import load_sequence
    from thermodepth.metrics import NoValidPixelsError, depth_errors
    from thermodepth.predict import predict_depth
    from thermodepth.vivid import depth_groups

    at_size = dataclasses.replace(
        params, train=dataclasses.replace(params.train, height=size[0], width=size[1])
    )

    def eager(raws: np.ndarray) -> np.ndarray:
        return predict_depth(model, raws, at_size, batch_size=len(raws))

    def at_model_size(run: Callable[[np.ndarray], np.ndarray]) -> Callable[..., np.ndarray]:
        return lambda raws: run(np.stack([resize_thermal(f, *size) for f in raws]))

    runners: dict[str, Callable[[np.ndarray], np.ndarray]] = {"eager": eager}
    for name, content in variants.items():
        runners[name] = at_model_size(onnx_runner(content, 1, "all"))
    lo, cap = params.eval.min_depth, params.eval.max_depth[scene]
    trained = f"{params.train.height}x{params.train.width}"
    print(f"\naccuracy ({scene}, network run at {size[0]}x{size[1]}, trained at {trained})")
    print(
        f"{'group':<14} {'frames':>6} " + " ".join(f"{n:>12}" for n in runners) + "   rel. to eager"
    )
    for group in depth_groups(scene):
        seqs = [load_sequence(processed, n) for n in read_split(processed, "test", group)]
        index = [(s, i) for s in seqs for i in range(len(s))]
        picks = np.linspace(0, len(index) - 1, min(limit, len(index))).round().astype(int)
        scores: dict[str, list[float]] = {n: [] for n in runners}
        for start in range(0, len(picks), 16):
            chunk = [index[k] for k in picks[start : start + 16]]
            raws = np.stack([s.read_thermal(i) for s, i in chunk])
            gts = [s.read_depth(i) for s, i in chunk]
            preds = {n: run(raws) for n, run in runners.items()}
            for j, gt in enumerate(gts):
                try:
                    row = {n: depth_errors(gt, p[j], lo, cap)["abs_rel"] for n, p in preds.items()}
                except NoValidPixelsError:
                    continue
                for n, v in row.items():
                    scores[n].append(v)
        means = {n: float(np.mean(v)) for n, v in scores.items()}
        rel = " ".join(f"{n} {means[n] / means['eager'] - 1:+.4%}" for n in means if n != "eager")
        print(
            f"{group:<14} {len(scores['eager']):>6} "
            + " ".join(f"{means[n]:>12.5f}" for n in runners)
            + f"   {rel}"
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--checkpoint", type=Path, default=None, help="default: untrained network")
    parser.add_argument("--processed", type=Path, default=None, help="processed dataset root")
    parser.add_argument("--scene", default="indoor", choices=("indoor", "outdoor"))
    parser.add_argument("--sizes", default="256x320,64x80")
    parser.add_argument("--threads", default="1,2")
    parser.add_argument("--seconds", type=float, default=3.0, help="per variant")
    parser.add_argument("--calibration-frames", type=int, default=64)
    parser.add_argument(
        "--variants",
        default="eager,eager-cl,onnx-disable,onnx-basic,onnx-extended,onnx-all,onnx-int8",
    )
    parser.add_argument("--accuracy", action="store_true")
    parser.add_argument("--accuracy-frames", type=int, default=300, help="per test group")
    parser.add_argument(
        "--accuracy-size",
        default=None,
        help="HxW the networks run at for --accuracy, and the int8 calibration frames' size "
        "(default: the checkpoint's training resolution)",
    )
    args = parser.parse_args()

    model, params = load_network(args.checkpoint)
    run_size = (params.train.height, params.train.width)
    if args.accuracy_size:
        rh, rw = (int(v) for v in args.accuracy_size.split("x"))
        run_size = (rh, rw)
    wanted = args.variants.split(",")
    float_model = build_onnx(model, params).SerializeToString()
    models = {"onnx": float_model}
    if "onnx-int8" in wanted or args.accuracy:
        tick = time.perf_counter()
        calib = bench_frames(
            args.processed,
            args.scene,
            args.calibration_frames,
            run_size,
        )
        int8 = quantize_int8(build_onnx(model, params), calib)
        models["onnx-int8"] = int8.SerializeToString()
        source = "training split" if args.processed else "random frames"
        took = time.perf_counter() - tick
        print(f"int8: calibrated on {len(calib)} frames ({source}) in {took:.0f} s")
    if args.accuracy:
        if args.processed is None:
            parser.error("--accuracy needs --processed")
        accuracy(
            model,
            params,
            {"onnx": float_model, "onnx-int8": models["onnx-int8"]},
            args.processed,
            args.scene,
            args.accuracy_frames,
            run_size,
        )

    load = os.getloadavg()[0]
    print(
        f"\ncpu cores {os.cpu_count()}, torch {torch.__version__}, load average (1 min) {load:.2f}"
    )
    print(f"{'size':<8} {'threads':>7} {'variant':<14} {'ms/frame':>9} {'frames/s':>9}", end="")
    print(f" {'vs eager':>9} {'load':>5}")
    for size in args.sizes.split(","):
        h, w = (int(v) for v in size.split("x"))
        frames = bench_frames(args.processed, args.scene, 16, (h, w))
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            base = None
            for variant in wanted:
                if variant == "eager":
                    run = eager_runner(model, params, channels_last=False)
                elif variant == "eager-cl":
                    run = eager_runner(model, params, channels_last=True)
                elif variant == "onnx-int8":
                    run = onnx_runner(models["onnx-int8"], threads, "all")
                else:
                    run = onnx_runner(float_model, threads, variant.removeprefix("onnx-"))
                sec = time_variant(run, frames, args.seconds)
                base = sec if variant == "eager" else base
                ratio = f"{base / sec:.2f}x" if base else "-"
                row = f"{size:<8} {threads:>7} {variant:<14} {sec * 1e3:>9.1f} {1 / sec:>9.1f}"
                print(f"{row} {ratio:>9} {os.getloadavg()[0]:>5.2f}", flush=True)
        set_memory_format(model, torch.contiguous_format)


if __name__ == "__main__":
    main()
