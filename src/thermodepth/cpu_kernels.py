"""Which CPU vector kernels a process computes with (``train.cpu_kernels``, params.yaml).

PyTorch's own operators (ATen), oneDNN (convolutions) and MKL (matrix products, linear solves)
each choose a code path by the CPU they find: AVX-512 or AVX2, and MKL also by the vendor. The
paths add floats in different orders, so without a setting the same seed gives other weights
on another kind of CPU (measured: an AVX2 AMD EPYC against the AVX-512 machines the outputs
were committed from, README "Threads and CPU kernels").

``portable`` fixes all three before the process computes anything:

- ``ATEN_CPU_CAPABILITY=avx2``: ATen's AVX2 kernels, also on a CPU with AVX-512;
- ``ONEDNN_MAX_CPU_ISA=AVX2``: oneDNN's AVX2 kernels at most;
- ``MKL_CBWR=COMPATIBLE``: MKL's conditional numerical reproducibility on the branch its
  documentation names for Intel and non-Intel CPUs alike (its ``AVX2`` branch is Intel-only:
  on this project's AMD machines MKL reports its automatic branch for it).

``native`` leaves the choice to the libraries (PyTorch's default, so upstream's), the fastest
on each CPU. Both libraries read their setting once, at their first use, so
:func:`apply_cpu_kernels` must run before the first computation; it checks ATen and MKL after
setting them and raises where one was already fixed. The environment variables are inherited
by the processes the stage starts (DataLoader workers, torchrun workers).
"""

from __future__ import annotations

import ctypes
import os
from pathlib import Path
from types import MappingProxyType

import torch

from thermodepth.params import CpuKernels

PORTABLE_ENV = MappingProxyType(
    {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2", "MKL_CBWR": "COMPATIBLE"}
)
# what torch.backends.cpu.get_cpu_capability() reports under PORTABLE_ENV
PORTABLE_CAPABILITY = "AVX2"
# mkl_cbwr_get(MKL_CBWR_BRANCH) of the COMPATIBLE branch (mkl_cbwr.h: MKL_CBWR_COMPATIBLE)
_MKL_CBWR_BRANCH = 1
_MKL_CBWR_COMPATIBLE = 3


def mkl_branch() -> int | None:
    """MKL's numerical-reproducibility branch in this process (``mkl_cbwr_get``), fixed at MKL's
    first use; None where the torch build does not export the call (MKL not linked)."""
    lib = Path(torch.__file__).parent / "lib" / "libtorch_cpu.so"
    try:
        get = ctypes.CDLL(str(lib)).mkl_serv_cbwr_get
    except (OSError, AttributeError):
        return None
    get.restype, get.argtypes = ctypes.c_int, [ctypes.c_int]
    return int(get(_MKL_CBWR_BRANCH))


def apply_cpu_kernels(setting: CpuKernels) -> None:
    """Fix (``portable``) or release (``native``) the CPU kernels of this process and its children.

    ``native`` removes the three variables from the environment, for the processes started
    from here; this process keeps what it started with.

    Raises:
        RuntimeError: ``portable`` after ATen or MKL had already chosen other kernels (a
            computation ran first), or on a CPU without AVX2.
    """
    if setting == "native":
        for key in PORTABLE_ENV:
            os.environ.pop(key, None)
        return
    if setting != "portable":
        raise ValueError(f"cpu_kernels: expected 'portable' or 'native', got {setting!r}")
    os.environ.update(PORTABLE_ENV)
    found = torch.backends.cpu.get_cpu_capability()
    if found != PORTABLE_CAPABILITY:
        raise RuntimeError(
            f"train.cpu_kernels: portable: PyTorch runs {found} kernels, not "
            f"{PORTABLE_CAPABILITY}: either this CPU has no AVX2 (set train.cpu_kernels: "
            "native) or something computed before apply_cpu_kernels was called"
        )
    branch = mkl_branch()
    if branch is not None and branch != _MKL_CBWR_COMPATIBLE:
        raise RuntimeError(
            f"train.cpu_kernels: portable: MKL runs on branch {branch}, not COMPATIBLE "
            f"({_MKL_CBWR_COMPATIBLE}): MKL was used before apply_cpu_kernels was called"
        )


def cpu_kind() -> str:
    """The kernels this process computes with, for records: ``"portable"`` under
    :data:`PORTABLE_ENV`, else the instruction set ATen chose (``"AVX2"``, ``"AVX512"``)."""
    found = torch.backends.cpu.get_cpu_capability()
    pinned = all(os.environ.get(k) == v for k, v in PORTABLE_ENV.items())
    if pinned and found == PORTABLE_CAPABILITY and mkl_branch() in (None, _MKL_CBWR_COMPATIBLE):
        return "portable"
    return found
