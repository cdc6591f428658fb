"""Named scenarios: flat config overrides with a one-line description each — the core figures
(:mod:`.base`), the paper's other figures (:mod:`.paper`) and the 7-DoF arm (:mod:`.spatial`),
in one read-only catalogue."""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

from vacjax.errors import ConfigError
from vacjax.setup.scenarios import base, human, paper, spatial
from vacjax.setup.scenarios.base import DEFAULT_SCENARIO

__all__ = ["SCENARIOS", "DEFAULT_SCENARIO", "scenario_overrides", "list_scenarios"]

SCENARIOS = MappingProxyType({**base.SCENARIOS, **paper.SCENARIOS, **spatial.SCENARIOS,
                              **human.SCENARIOS})


def scenario_overrides(name: str) -> dict[str, Any]:
    """The flat overrides of scenario ``name`` (a fresh dict)."""
    if name not in SCENARIOS:
        raise ConfigError(
            f"--scenario {name!r}: unknown scenario; expected one of {sorted(SCENARIOS)} "
            f"(vacjax simulate --list describes them)"
        )
    return dict(SCENARIOS[name][1])


def list_scenarios() -> list[tuple[str, str]]:
    """(name, description) of every scenario, in catalogue order."""
    return [(k, v[0]) for k, v in SCENARIOS.items()]
