"""``vacjax certify SPEC.toml --out DIR``: run a gain set on a distribution until it can state
"P(failure) ≤ ε with confidence 1 − β" (exact one-sided Clopper–Pearson bound), in sequential
resumable batches, with a per-failure-mode breakdown and replayable failure examples
(docs/certify.md).

Files: ``bounds`` (the binomial bounds and the zero-failure plan), ``spec`` (the spec and the
failure modes), ``run`` (the batches and their checkpoint), ``report`` (certificate.json,
report.md), ``command`` (``vacjax certify``).
"""

from __future__ import annotations

from .bounds import lower_bound, max_failures, upper_bound, zero_failure_n
from .command import main, register
from .spec import CERTIFY_FIELDS, FAILURE_FIELDS, MODES, CertifySpec, load_spec

__all__ = ["CERTIFY_FIELDS", "FAILURE_FIELDS", "MODES", "CertifySpec", "load_spec",
           "lower_bound", "main", "max_failures", "register", "upper_bound", "zero_failure_n"]
