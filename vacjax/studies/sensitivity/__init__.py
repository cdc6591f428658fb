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

import lazy_loader as _lazy_loader

# The command registers without importing JAX; the study's modules load on first use.
__getattr__, __dir__, __all__ = _lazy_loader.attach(
    __name__,
    submodules=["analysis", "command", "evaluate", "outputs", "sampling", "spec"],
    submod_attrs={"command": ["DEFAULT_SPEC", "main", "register", "run"],
                  "spec": ["Factor", "Spec", "load"]},
)
