"""``vacjax sensitivity``: a global sensitivity analysis of the paper's claims C1–C14 over the
modelling assumptions the paper leaves open or the experiment-like reading adds (docs/
sensitivity.md).

Files: ``spec`` (the factors, their ranges and sources, the design sizes; every check before
tracing), ``sampling`` (SALib's Morris and Saltelli designs and indices), ``evaluate`` (running
the sample points as vmapped batches of randomised instances on few compiled programs),
``analysis`` (each claim's test statistic and verdict per point, the verdict's threshold),
``outputs`` (SENSITIVITY.md, sensitivity.json, the figures), ``command`` (the command).
"""

from __future__ import annotations

from vacjax import lazy

_API = {
    "main": (".command", "main"),
    "register": (".command", "register"),
    "run": (".command", "run"),
    "DEFAULT_SPEC": (".command", "DEFAULT_SPEC"),
    "load_spec": (".spec", "load"),
    "Factor": (".spec", "Factor"),
    "Spec": (".spec", "Spec"),
}

__all__ = sorted(_API)

__getattr__, __dir__ = lazy.namespace(__name__, globals(), _API)
