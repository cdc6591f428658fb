"""Where each chunk of a store lives (metrics, grid, instances, chunk size), readable from the
store's own attributes without resolving the spec."""

from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Mapping

import numpy as np


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where each chunk lives in a store: what :func:`verify_store` needs, readable from the
    store's own attributes (no spec resolution, no JAX)."""

    metrics: tuple[str, ...]
    grid: tuple[int, ...]
    instances: int
    chunk: int

    @property
    def n_cells(self) -> int:
        return int(np.prod(self.grid, dtype=int))

    @property
    def chunks_per_cell(self) -> int:
        return math.ceil(self.instances / self.chunk)

    def region(self, cell: int, block: int) -> tuple:
        lo = block * self.chunk
        hi = min(lo + self.chunk, self.instances)
        grid = tuple(int(i) for i in np.unravel_index(cell, self.grid)) if self.grid else ()
        return grid + (slice(lo, hi),)

    @classmethod
    def from_attrs(cls, attrs: Mapping[str, Any]) -> "Layout":
        d = json.loads(attrs["spec_json"])
        return cls(tuple(d["metrics"]), tuple(len(a["values"]) for a in d["axes"]),
                   int(d["instances"]), int(attrs["chunk"]))
