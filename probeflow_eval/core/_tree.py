"""Batch-aware helpers for conditions: None, a tensor with a leading batch dim, or nested dict/list/tuple.

Non-tensor leaves (strings, ints, ...) are passed through untouched: they are not per-sample.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

#: What ``encode`` returns and solvers slice: a tensor or a nested dict/list/tuple of tensors, each batch-first.
Cond = Any


def tree_map(fn: Callable[[torch.Tensor], torch.Tensor], tree: Cond) -> Cond:
    if isinstance(tree, torch.Tensor):
        return fn(tree)
    if isinstance(tree, dict):
        return type(tree)((k, tree_map(fn, v)) for k, v in tree.items())
    if isinstance(tree, tuple) and hasattr(tree, "_fields"):  # namedtuple
        return type(tree)(*(tree_map(fn, v) for v in tree))
    if isinstance(tree, (list, tuple)):
        return type(tree)(tree_map(fn, v) for v in tree)
    return tree


def tree_tensors(tree: Cond, path: str = "cond") -> list[tuple[str, torch.Tensor]]:
    """All tensor leaves with a readable path, e.g. ``cond['obs'][0]``."""
    if isinstance(tree, torch.Tensor):
        return [(path, tree)]
    if isinstance(tree, dict):
        return [leaf for k, v in tree.items() for leaf in tree_tensors(v, f"{path}[{k!r}]")]
    if isinstance(tree, (list, tuple)):
        return [leaf for i, v in enumerate(tree) for leaf in tree_tensors(v, f"{path}[{i}]")]
    return []


def check_batch(tree: Cond, batch: int) -> None:
    """Every tensor leaf must have a leading batch dim of ``batch``."""
    for path, leaf in tree_tensors(tree):
        if leaf.ndim == 0 or leaf.shape[0] != batch:
            raise ValueError(
                f"{path} must have a leading batch dimension of {batch} (the batch size of x0), "
                f"got shape {tuple(leaf.shape)}"
            )


def take(tree: Cond, index: torch.Tensor) -> Cond:
    """Rows ``index`` of every tensor leaf."""
    return tree_map(lambda t: t.index_select(0, index.to(t.device)), tree)


def head(tree: Cond, k: int) -> Cond:
    """The first ``k`` rows of every tensor leaf (views, no copy)."""
    return tree_map(lambda t: t[:k], tree)
