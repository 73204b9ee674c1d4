"""PyTorch access to the `future_nodes` dataset.

    from unitedvln.torch import FutureNodesDataset, collate
    loader = torch.utils.data.DataLoader(FutureNodesDataset("out/default"), batch_size=8, collate_fn=collate)
    for batch in loader: batch["future"], batch["mask"], batch["target"]
"""

from __future__ import annotations

from typing import Any, Dict, List, Optional, Sequence

try:
    import torch
except ImportError as e:  # pragma: no cover - depends on the environment
    raise ImportError("unitedvln.torch needs PyTorch, which is not installed: pip install torch") from e

import numpy as np

from .future_nodes import FutureNodes

__all__ = ["FutureNodesDataset", "collate"]


def _to_tensor(v: Any) -> Any:
    if isinstance(v, np.ndarray):
        return torch.from_numpy(v)
    if isinstance(v, np.generic):
        return torch.tensor(v.item(), dtype=torch.int64 if np.issubdtype(v.dtype, np.integer) else None)
    if isinstance(v, bool):
        return torch.tensor(v)
    if isinstance(v, int):
        return torch.tensor(v, dtype=torch.int64)
    return v


class FutureNodesDataset(torch.utils.data.Dataset):
    """The records of `unitedvln.FutureNodes` as tensors: arrays become tensors of the same
    dtype and shape, `target` and `step` 0-d int64 tensors, `episode_id` stays a str."""

    def __init__(self, root: str, max_candidates: Optional[int] = None, split: Optional[str] = None):
        self.nodes = FutureNodes(root, max_candidates=max_candidates, split=split)

    def __len__(self) -> int:
        return len(self.nodes)

    def __getitem__(self, i: int) -> Dict[str, Any]:
        return {k: _to_tensor(v) for k, v in self.nodes[i].items()}


def collate(records: Sequence[Dict[str, Any]]) -> Dict[str, Any]:
    """Stacks records into a batch: tensors (and numpy arrays or numbers) along a new first
    dimension, strings into lists. Every record must have the same keys (view_embeddings is
    in all or none) and the same padded candidate count."""
    if not records:
        raise ValueError("collate: no records")
    keys = list(records[0].keys())
    for j, r in enumerate(records):
        if set(r.keys()) != set(keys):
            diff = sorted(set(r.keys()) ^ set(keys))
            raise ValueError(f"collate: record {j} differs from record 0 in keys {diff}")
    batch: Dict[str, Any] = {}
    for k in keys:
        vs: List[Any] = [records[j][k] for j in range(len(records))]
        if all(isinstance(v, str) for v in vs):
            batch[k] = vs
            continue
        ts = [_to_tensor(v) for v in vs]
        if not all(isinstance(t, torch.Tensor) for t in ts):
            batch[k] = vs
            continue
        shapes = {tuple(t.shape) for t in ts}
        if len(shapes) > 1:
            raise ValueError(
                f"collate: {k} has shapes {sorted(shapes)} across the batch (records of datasets padded to "
                f"different max_candidates? pass the same max_candidates to each)"
            )
        batch[k] = torch.stack(ts)
    return batch
