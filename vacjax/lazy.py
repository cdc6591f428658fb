"""Package namespaces that resolve on first use (PEP 562): a package lists its public names and
the modules they live in, and importing the package loads none of them. ``vacjax`` and
``vacjax.studies.paper`` use it so that processes that only draw figures or read results start
without JAX."""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any, Callable


def namespace(package: str, scope: dict, api: dict[str, tuple[str, str | None]]
              ) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """(``__getattr__``, ``__dir__``) of ``package`` whose module globals are ``scope``: a name of
    ``api`` (name → (module, attribute), the attribute None for the module itself) is imported on
    first use and kept (a module name with a leading dot is relative to the package); any other
    public name that is a submodule of the package is imported."""

    def __getattr__(name: str) -> Any:
        if name in api:
            module, attr = api[name]
            mod = importlib.import_module(module, package)
            value = mod if attr is None else getattr(mod, attr)
        elif not name.startswith("_") and importlib.util.find_spec(f"{package}.{name}"):
            # a subpackage or module; its own submodules are imported as usual
            value = importlib.import_module(f"{package}.{name}")
        else:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        scope[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted(set(scope) | set(api))

    return __getattr__, __dir__
