"""The error every configuration check raises (a ``ValueError``, so callers that catch those keep
working): the message names the key, the value and what was expected."""

from __future__ import annotations

from typing import Any


class ConfigError(ValueError):
    """A configuration value is unknown, malformed or out of range.

    ``key``, ``value`` and ``expected`` (when set) are the parts of the one-line message, for
    callers that re-word it in their own context."""

    def __init__(self, message: str, *, key: str | None = None, value: Any = None,
                 expected: str | None = None):
        super().__init__(message)
        self.key, self.value, self.expected = key, value, expected
