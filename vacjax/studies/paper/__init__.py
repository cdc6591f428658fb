"""``vacjax paper``: reproduce Chen & Ro (2023) — every paper scenario over randomised instances,
a figure gallery laid out like the paper's, and its 14 claims tested with bootstrap confidence
intervals (REPORT.md, verdicts.json, metrics.npz). What it runs and writes is in docs/paper.md.

Files: ``run`` (running the scenarios), ``claims`` (statistics and the claims C1–C14),
``gallery`` (the figures), ``readings`` (the idealised and experiment-like readings, the
ablation and REPORT.md), ``command`` (the ``vacjax paper`` command).
"""

from __future__ import annotations

from . import readings
from .readings import SUMMARY_METRICS, write_report
from .claims import (BOOTSTRAP, OVERSHOOT, POS_TRACKS, TRACKS, Claim, Test, bootstrap_ci,
                     build_claims)
from .command import main, register
from .gallery import FIG17, FIG_TITLES, PANEL_LETTERS, plot_fig17
from .run import (QUICK_DPI, QUICK_DURATION, QUICK_INSTANCES, Result, draw_instances,
                  load_configs, run_all)

__all__ = [
    "BOOTSTRAP", "Claim", "FIG17", "FIG_TITLES", "OVERSHOOT", "PANEL_LETTERS", "POS_TRACKS",
    "QUICK_DPI", "QUICK_DURATION", "QUICK_INSTANCES", "Result", "SUMMARY_METRICS", "TRACKS",
    "Test",
    "bootstrap_ci", "build_claims", "draw_instances", "load_configs", "main", "plot_fig17",
    "readings", "register", "run_all", "write_report",
]
