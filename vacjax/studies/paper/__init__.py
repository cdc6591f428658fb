"""``vacjax paper``: reproduce Chen & Ro (2023) — every paper scenario over randomised instances,
a figure gallery laid out like the paper's, and its 14 claims tested with bootstrap confidence
intervals (REPORT.md, verdicts.json, metrics.npz). What it runs and writes is in docs/paper.md.

Files: ``run`` (running the scenarios), ``claims`` (statistics and the claims C1–C14),
``gallery`` (the figures), ``readings`` (the idealised and experiment-like readings, the
ablation and REPORT.md), ``command`` (the ``vacjax paper`` command).
"""

from __future__ import annotations

import lazy_loader as _lazy_loader

# Names resolve on first use, so the processes that draw the gallery (which import ``gallery``
# and ``result`` only) start without JAX.
__getattr__, __dir__, __all__ = _lazy_loader.attach(
    __name__,
    submodules=["claims", "command", "gallery", "readings", "result", "run"],
    submod_attrs={
        "readings": ["SUMMARY_METRICS", "write_report"],
        "claims": ["BOOTSTRAP", "OVERSHOOT", "POS_TRACKS", "TRACKS", "Claim", "Test",
                   "bootstrap_ci", "build_claims"],
        "command": ["main", "register"],
        "gallery": ["FIG17", "FIG_TITLES", "PANEL_LETTERS", "plot_fig17"],
        "result": ["Result"],
        "run": ["QUICK_DPI", "QUICK_DURATION", "QUICK_INSTANCES", "draw_instances",
                "load_configs", "run_all"],
    },
)
