"""Completion markers: one file per written chunk under ``_done/``, holding the checksums of the
chunk's metrics as stored."""

from __future__ import annotations

import hashlib
import json
import pathlib
import time

import numpy as np


DONE_DIR = "_done"


def _marker(store: pathlib.Path, cell: int, block: int) -> pathlib.Path:
    return store / DONE_DIR / f"{cell:06d}-{block:05d}"


def done_chunks(store: pathlib.Path) -> set[tuple[int, int]]:
    """(cell, block) of every completion marker (not yet checked against its checksums)."""
    d = store / DONE_DIR
    if not d.is_dir():
        return set()
    out = set()
    for p in d.iterdir():
        a, _, b = p.name.partition("-")
        if a.isdigit() and b.isdigit():
            out.add((int(a), int(b)))
    return out


def chunk_digest(values: np.ndarray) -> str:
    """Checksum of one metric's chunk as stored (float32 bytes, NaN payloads included)."""
    v = np.ascontiguousarray(np.asarray(values, np.float32))
    return hashlib.blake2b(v.tobytes(), digest_size=16).hexdigest()


def _write_marker(store: pathlib.Path, cell: int, block: int, digests: dict[str, str],
                  process: int, fingerprint_id: str) -> None:
    from vacjax import outputs

    body = {"process": process, "time": time.time(), "fingerprint": fingerprint_id,
            "digest": digests}
    # No fsync: the chunk's data is not flushed either, and a marker that outlives its data (a
    # power cut) fails its checksum on the next verification, which recomputes the chunk.
    outputs.atomic_write_bytes(_marker(store, cell, block), json.dumps(body).encode(),
                               fsync=False)


def _read_marker(store: pathlib.Path, cell: int, block: int) -> dict | None:
    try:
        body = json.loads(_marker(store, cell, block).read_text())
    except (OSError, ValueError):
        return None
    return body if isinstance(body, dict) else None
