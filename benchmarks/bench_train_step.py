"""One self-supervised training step: features reused vs. upstream's recomputation.

A step = batch of 3-frame groups, depth of all 3 frames, poses in both directions for both
references, compute_losses (Eq. 3), backward, Adam. Variants:

- ``ours``: :meth:`DepthPoseNet.predict_group` — 3 encoder passes, anomaly detection off.
- ``recompute``: SC-SfMLearner's call pattern (``disp_net`` per frame, ``pose_net(a, b)``
  encoding both frames) — 3 + 8 = 11 encoder passes, anomaly detection off.
- ``upstream``: ``recompute`` with ``torch.autograd.set_detect_anomaly(True)``, which upstream's
  train.py sets globally.

Each (variant, size) runs in its own subprocess so that its peak resident memory is its own:
``resource.getrusage(RUSAGE_SELF).ru_maxrss`` in the child (tracemalloc does not see PyTorch's
C++ allocations). Memory is reported as the peak and as the growth over the RSS after model
construction. Timings are medians over ``--steps`` steps after one warm-up step; ratios come from
one run of this script. Single-threaded by default (shared 2-core machines).

Usage: ``python benchmarks/bench_train_step.py [--steps 2] [--sizes 128x160 256x320]``
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import torch

from thermodepth.camera import centred_intrinsics
from thermodepth.losses import compute_losses
from thermodepth.models import DepthPoseNet, GroupPrediction
from thermodepth.params import load_params

VARIANTS = ("ours", "recompute", "upstream")


def _recompute_group(
    net: DepthPoseNet, tgt: torch.Tensor, refs: list[torch.Tensor]
) -> GroupPrediction:
    """SC-SfMLearner's train.py call pattern: the encoder runs for every depth and pose call."""
    return GroupPrediction(
        tgt_disps=net(tgt),
        ref_disps=[net(r) for r in refs],
        poses=[net.pose(tgt, r) for r in refs],  # no features given: encodes both frames
        poses_inv=[net.pose(r, tgt) for r in refs],
    )


def run_child(variant: str, height: int, width: int, batch: int, steps: int, threads: int) -> dict:
    """Time ``steps`` training steps (after one warm-up) in this process; return stats."""
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    params = load_params()
    net = DepthPoseNet(params.model).train()
    optimizer = torch.optim.Adam(net.parameters(), lr=params.train.lr)
    rss_model = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    net_in = [torch.randn(batch, 1, height, width) for _ in range(3)]
    loss_img = [torch.rand(batch, 1, height, width) for _ in range(3)]
    K = torch.from_numpy(centred_intrinsics(0.8 * width, height, width)).float()
    K = K.expand(batch, 3, 3).contiguous()
    torch.autograd.set_detect_anomaly(variant == "upstream")

    times = []
    for i in range(steps + 1):
        start = time.perf_counter()
        if variant == "ours":
            pred = net.predict_group(net_in[1], [net_in[0], net_in[2]])
        else:
            pred = _recompute_group(net, net_in[1], [net_in[0], net_in[2]])
        terms = compute_losses(
            loss_img[1], [loss_img[0], loss_img[2]], pred.tgt_depths, pred.ref_depths,
            pred.poses, pred.poses_inv, K, params.loss,
        )  # fmt: skip
        optimizer.zero_grad(set_to_none=True)
        terms.total.backward()
        optimizer.step()
        if i > 0:  # step 0 is warm-up (allocator, Adam state)
            times.append(time.perf_counter() - start)
    rss_peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return {
        "variant": variant,
        "size": f"{height}x{width}",
        "step_s": statistics.median(times),
        "peak_rss_mib": rss_peak / 1024,  # ru_maxrss is KiB on Linux
        "step_rss_mib": (rss_peak - rss_model) / 1024,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--sizes", nargs="+", default=["256x320", "128x160"])
    parser.add_argument("--variants", nargs="+", default=list(VARIANTS), choices=VARIANTS)
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=2, help="timed steps after one warm-up")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--child", nargs=3, metavar=("VARIANT", "H", "W"), help=argparse.SUPPRESS)
    args = parser.parse_args()

    if args.child:
        variant, h, w = args.child[0], int(args.child[1]), int(args.child[2])
        print(json.dumps(run_child(variant, h, w, args.batch, args.steps, args.threads)))
        return

    print(f"batch {args.batch}, 3 frames, fwd+bwd+Adam, {args.threads} thread(s), "
          f"median of {args.steps} steps; memory = ru_maxrss of a subprocess per row")  # fmt: skip
    print(
        f"{'size':>8} {'variant':>10} {'step s':>8} {'peak MiB':>9} {'step MiB':>9} {'vs ours':>8}"
    )
    for size in args.sizes:
        h, w = (int(x) for x in size.split("x"))
        rows = {}
        for variant in args.variants:
            cmd = [sys.executable, __file__, "--child", variant, str(h), str(w),
                   "--batch", str(args.batch), "--steps", str(args.steps),
                   "--threads", str(args.threads)]  # fmt: skip
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            rows[variant] = json.loads(out.strip().splitlines()[-1])
        base = rows.get("ours")
        for variant, r in rows.items():
            ratio = f"{r['step_s'] / base['step_s']:.2f}x" if base else "-"
            print(f"{size:>8} {variant:>10} {r['step_s']:8.2f} {r['peak_rss_mib']:9.0f} "
                  f"{r['step_rss_mib']:9.0f} {ratio:>8}")  # fmt: skip


if __name__ == "__main__":
    main()
