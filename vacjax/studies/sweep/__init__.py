"""``vacjax sweep``: Monte-Carlo studies over a grid of configurations, stored as a resumable
Zarr store — spec parsing, the plan (cells → compiled Setup groups → chunks), the sharded
evaluation and the store. The spec format and how a grid maps onto compiled programs are in
docs/sweep.md; every spec key with its default and units in docs/config.md.

Bit-reproducibility: an instance's inputs depend on ``(seed, cell, index)`` only, and its
lane in the fixed-width program is ``index mod W`` (on the CPU; W from the arm and the spec's
instances per cell, :func:`program_width`), so its bits do not depend on the chunk size, the
cell's other instances or ``--cells``.

Files, from the bottom up: ``spec`` (the spec and its cells), ``layout`` (where a chunk lives),
``memory`` (working memory per instance and device), ``plan`` (cells → groups → chunks → calls),
``evaluate`` (one call's inputs and metrics), ``markers`` (completion markers with checksums),
``fingerprints`` (what determines a store's bits), ``metadata`` (reading a store's attributes),
``verify`` (chunks against their checksums), ``store`` (create, check, repair, open),
``run`` (a sweep into its store), ``dry_run`` (``--dry-run`` estimates), ``command`` (the
``vacjax sweep`` and ``vacjax verify`` commands).
"""

from __future__ import annotations

from vacjax.setup import config as config_lib

from .command import init_distributed, main, main_verify, register
from .dry_run import COMPILE_HINT_S, RATE_HINT, calibrate, describe
from .evaluate import (_call_inputs, _slot, collect_units, dispatch_units, evaluate_blocks,
                       evaluate_cell, evaluate_chunk, evaluate_units)
from .fingerprints import FINGERPRINT_KEYS, fingerprint, fingerprint_id
from .layout import Layout
from .markers import DONE_DIR, _write_marker, chunk_digest, done_chunks
from .memory import (DEFAULT_MEMORY_MB, WORKSPACE_FACTOR, available_memory_mb,
                     bytes_per_instance, carry_bytes, check_batch_memory)
from .metadata import _open_attrs, describe_husk, spec_of_store
from .plan import (AUTO_BATCH, MAX_AUTO_CHUNK, MIN_PROGRAM_BATCH, PROGRAM_WIDTH, Plan,
                   make_plan, program_width)
from .run import FAIL_ENV, run_sweep
from .spec import (SPEC_SECTIONS, SWEEP_FIELDS, SWEEP_KEYS, Axis, Spec, SweepError,
                   cell_configs, cell_index_tuple, cell_overrides, load_spec, parse_spec)
from .store import (FLAG_METRICS, axis_units, check_store, create_store, open_store,
                    repair_layout, store_bytes)
from .verify import Verification, verify_store

__all__ = [
    "AUTO_BATCH", "Axis", "COMPILE_HINT_S", "DEFAULT_MEMORY_MB", "DONE_DIR", "FAIL_ENV",
    "FINGERPRINT_KEYS", "FLAG_METRICS", "Layout", "MAX_AUTO_CHUNK", "MIN_PROGRAM_BATCH",
    "PROGRAM_WIDTH", "Plan", "RATE_HINT", "SPEC_SECTIONS", "SWEEP_FIELDS", "SWEEP_KEYS", "Spec",
    "SweepError", "Verification", "WORKSPACE_FACTOR", "_call_inputs", "_open_attrs", "_slot",
    "_write_marker", "available_memory_mb", "axis_units", "bytes_per_instance", "calibrate",
    "carry_bytes", "cell_configs", "cell_index_tuple", "cell_overrides", "check_batch_memory",
    "check_store", "chunk_digest", "collect_units", "config_lib", "create_store", "describe",
    "describe_husk", "dispatch_units", "done_chunks", "evaluate_blocks", "evaluate_cell", "evaluate_chunk", "evaluate_units",
    "fingerprint", "fingerprint_id", "init_distributed", "load_spec", "main", "main_verify",
    "make_plan", "open_store", "parse_spec", "program_width", "register", "repair_layout",
    "run_sweep", "spec_of_store", "store_bytes", "verify_store",
]
