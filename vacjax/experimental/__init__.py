"""Experimental parts: not in the public API, not used by sweeps, the paper report or tuning,
and tested only by a smoke test in the default run (the rest under ``-m slow``). Each
subpackage's docstring states what it gives, what it costs and the versions it is tested with."""
