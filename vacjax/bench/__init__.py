"""``vacjax bench`` and the machinery it measures against: the NumPy + MuJoCo C reference peers
(:mod:`.reference`), the benchmark command (:mod:`.command`) and the cost of the fidelity models
(:mod:`.fidelity`). Nothing here is used to produce results; it measures and checks what does."""

from __future__ import annotations

from .command import main, register

__all__ = ["main", "register"]
