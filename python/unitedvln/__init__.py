"""Readers for the unitedvln pipeline's Parquet datasets.

`FutureNodes` reads the `future_nodes` dataset (one record per step, candidates padded);
`unitedvln.torch` wraps it as a PyTorch Dataset (needs `pip install torch`).
"""

from .future_nodes import IGNORE_INDEX, SCHEMA_VERSIONS, VIEWS, FutureNodes, FutureNodesError

__all__ = ["FutureNodes", "FutureNodesError", "IGNORE_INDEX", "SCHEMA_VERSIONS", "VIEWS"]
__version__ = "0.1.0"
