"""Tensor shape checks at function entry (kornia style: one clear message naming the argument)."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only: importing this module does not load torch
    from torch import Tensor


def check_shape(name: str, x: Tensor, shape: tuple[int | None, ...]) -> None:
    """Raise ValueError unless ``x`` has ``len(shape)`` dims and matches every non-None size.

    Example:
        >>> import torch
        >>> check_shape("depth", torch.zeros(2, 1, 4, 5), (None, 1, None, None))
        >>> check_shape("depth", torch.zeros(2, 3, 4, 5), (None, 1, None, None))
        Traceback (most recent call last):
        ...
        ValueError: depth: expected shape [*, 1, *, *], got [2, 3, 4, 5]
    """
    if x.dim() != len(shape) or any(
        s is not None and s != d for s, d in zip(shape, x.shape, strict=True)
    ):
        want = "[" + ", ".join("*" if s is None else str(s) for s in shape) + "]"
        raise ValueError(f"{name}: expected shape {want}, got {list(x.shape)}")
