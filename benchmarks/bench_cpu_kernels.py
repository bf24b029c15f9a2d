"""What ``train.cpu_kernels: portable`` costs: training steps under native and portable kernels.

Two child processes, one per setting (the libraries read it once per process), each with the
default network, Adam and one fixed random batch at the default training size. The parent asks
them for one step at a time, in turn, so that both see the same load on a shared machine; the
medians and their ratio come from one run. At the end each child prints a hash of its weights:
the two settings compute in other float orders, so the hashes differ on a machine where the
native kernels are not the portable ones.

Usage: ``python benchmarks/bench_cpu_kernels.py [--rounds 20] [--batch 4] [--size HxW]``
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import time
from typing import get_args

from thermodepth.params import CpuKernels

SETTINGS: tuple[CpuKernels, ...] = get_args(CpuKernels)[::-1]  # native first


def run_child(setting: CpuKernels, height: int, width: int, batch: int) -> None:
    """Serve steps: one line in (any), one JSON line out (seconds); EOF ends with the hash."""
    from thermodepth.cpu_kernels import apply_cpu_kernels, cpu_kind

    apply_cpu_kernels(setting)  # before torch computes anything

    import torch

    from thermodepth.camera import centred_intrinsics
    from thermodepth.params import load_params
    from thermodepth.training.loop import _make_model, train_step

    params = load_params()
    torch.set_num_threads(params.train.threads)
    torch.manual_seed(params.train.seed)
    model, optimizer = _make_model(params, torch.device("cpu"))
    model.train()
    gen = torch.Generator().manual_seed(1)
    K = torch.from_numpy(centred_intrinsics(0.8 * width, height, width)).float()
    batch_ = {
        "inputs": torch.randn(batch, 3, 1, height, width, generator=gen),
        "images": torch.rand(batch, 3, 1, height, width, generator=gen),
        "K": K.expand(batch, 3, 3).contiguous(),
    }
    train_step(model, optimizer, batch_, params)  # warm-up: allocator, Adam state
    print(json.dumps({"kind": cpu_kind()}), flush=True)
    for _ in sys.stdin:
        start = time.perf_counter()
        train_step(model, optimizer, batch_, params)
        print(json.dumps({"step_s": time.perf_counter() - start}), flush=True)
    digest = hashlib.sha256()
    for tensor in model.state_dict().values():
        digest.update(tensor.detach().contiguous().numpy().tobytes())
    print(json.dumps({"weights": digest.hexdigest()[:16]}), flush=True)


def _exchange(child: subprocess.Popen[str], line: str | None) -> dict:
    """Send ``line`` to a child (None: nothing, "": close its input) and read its JSON reply."""
    stdin, stdout = child.stdin, child.stdout
    assert stdin is not None and stdout is not None
    if line == "":
        stdin.close()
    elif line is not None:
        stdin.write(line)
        stdin.flush()
    return json.loads(stdout.readline())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    parser.add_argument("--rounds", type=int, default=20, help="timed steps per setting")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--size", default=None, help="HxW (default: params.yaml's train size)")
    parser.add_argument("--child", choices=SETTINGS, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.size is None:
        from thermodepth.params import load_params

        train = load_params().train
        args.size = f"{train.height}x{train.width}"
    height, width = (int(x) for x in args.size.split("x"))
    if args.child:
        run_child(args.child, height, width, args.batch)
        return

    from thermodepth.cpu_kernels import PORTABLE_ENV

    # neither child may inherit a pinned environment: native must start without it
    env = {k: v for k, v in os.environ.items() if k not in PORTABLE_ENV}
    children = {}
    for s in SETTINGS:
        cmd = [sys.executable, __file__, "--child", s, "--size", args.size,
               "--batch", str(args.batch)]  # fmt: skip
        children[s] = subprocess.Popen(
            cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env
        )
    kinds = {s: _exchange(p, None)["kind"] for s, p in children.items()}
    times: dict[str, list[float]] = {s: [] for s in SETTINGS}
    for i in range(args.rounds):
        for s in SETTINGS if i % 2 == 0 else SETTINGS[::-1]:
            times[s].append(_exchange(children[s], "step\n")["step_s"])
    hashes = {s: _exchange(p, "")["weights"] for s, p in children.items()}  # "": EOF
    for child in children.values():
        child.wait()
    print(f"train step {args.size}, batch {args.batch}, default params, one step of each in "
          f"turn, {args.rounds} rounds")  # fmt: skip
    print(f"{'setting':>9} {'kernels':>9} {'median s':>9} {'min s':>7} {'weights':>17}")
    for s in SETTINGS:
        print(f"{s:>9} {kinds[s]:>9} {statistics.median(times[s]):9.3f} {min(times[s]):7.3f} "
              f"{hashes[s]:>17}")  # fmt: skip
    ratio = statistics.median(times["portable"]) / statistics.median(times["native"])
    print(f"portable / native: {ratio:.2f}x (medians)")


if __name__ == "__main__":
    main()
