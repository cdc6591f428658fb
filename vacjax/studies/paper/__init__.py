"""``vacjax paper``: reproduce Chen & Ro (2023) — every paper scenario over randomised instances,
a figure gallery laid out like the paper's, and its 14 claims tested with bootstrap confidence
intervals (REPORT.md, verdicts.json, metrics.npz). What it runs and writes is in docs/paper.md.

Files: ``run`` (running the scenarios), ``claims`` (statistics and the claims C1–C14),
``gallery`` (the figures), ``readings`` (the idealised and experiment-like readings, the
ablation and REPORT.md), ``command`` (the ``vacjax paper`` command).
"""

from __future__ import annotations

from vacjax import lazy

# Names resolve on first use, so the processes that draw the gallery (which import ``gallery``
# and ``result`` only) start without JAX.
_API = {
    "readings": (".readings", None),
    "SUMMARY_METRICS": (".readings", "SUMMARY_METRICS"),
    "write_report": (".readings", "write_report"),
    **{name: (".claims", name) for name in (
        "BOOTSTRAP", "OVERSHOOT", "POS_TRACKS", "TRACKS", "Claim", "Test", "bootstrap_ci",
        "build_claims")},
    "main": (".command", "main"),
    "register": (".command", "register"),
    **{name: (".gallery", name) for name in ("FIG17", "FIG_TITLES", "PANEL_LETTERS",
                                            "plot_fig17")},
    "Result": (".result", "Result"),
    **{name: (".run", name) for name in ("QUICK_DPI", "QUICK_DURATION", "QUICK_INSTANCES",
                                        "draw_instances", "load_configs", "run_all")},
}

__all__ = sorted(_API)


__getattr__, __dir__ = lazy.namespace(__name__, globals(), _API)
