"""The closed loop as one Pallas (Triton) GPU kernel per block of instances — experimental.

Status. What it gives: one instance's step (:func:`vacjax.sim.rollout.advance`) traced to a
jaxpr, evaluated batch-minor (:mod:`.soa`) inside one kernel (:mod:`.kernel`) that keeps the
whole horizon in registers; measured on an H200 (jax 0.11.2), planar, 16 384 instances × 1 000
steps: 2.19 G steps/s, 15× XLA's closed loop. What it costs: 243–327 s to compile (0 s from the
persistent compilation cache in a second process), and ~110 JAX primitives re-implemented from
jaxpr internals that JAX does not keep stable. Tested with jaxlib 0.10.2 (the pinned one) and
0.11.2; under 0.12.1 its 7-DoF interpreter test does not finish. Results agree with the XLA
loop to float32 rounding, not bits. Sweeps, the paper report and tuning do not use it; the
default test run lowers one kernel, the interpreter and GPU tests run under ``-m slow``.

    from vacjax.experimental.fused import fused_run
    metrics = fused_run(setup)(params, batch)   # interpret=True off a GPU, slowly
"""

from __future__ import annotations

from .kernel import available, fused_run

__all__ = ["available", "fused_run"]
