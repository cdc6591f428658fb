"""Verification: every marked chunk re-read and compared with the checksums of its marker, and
the store's metadata checked."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from typing import Sequence

import numpy as np

from .layout import Layout
from .markers import DONE_DIR, _read_marker, chunk_digest, done_chunks
from .metadata import _consolidated, _open_attrs, _open_group, describe_husk
from .spec import SweepError


@dataclasses.dataclass
class Verification:
    """What :func:`verify_store` found: ``good`` chunks match their checksums; ``damaged`` maps
    a marked chunk to why it does not; ``missing`` chunks have no marker; ``layout`` lists
    metadata problems."""

    good: set
    damaged: dict
    missing: set
    layout: list

    @property
    def ok(self) -> bool:
        return not self.damaged and not self.layout

    def summary(self) -> str:
        n = len(self.good) + len(self.damaged) + len(self.missing)
        parts = [f"{len(self.good)}/{n} chunks verified"]
        if self.damaged:
            (c, b), why = sorted(self.damaged.items())[0]
            parts.append(f"{len(self.damaged)} damaged (e.g. cell {c} chunk {b}: {why})")
        if self.missing:
            parts.append(f"{len(self.missing)} not computed")
        if self.layout:
            parts.append("metadata: " + "; ".join(self.layout))
        return ", ".join(parts)


def _layout_problems(store: pathlib.Path, metrics: Sequence[str]) -> list[str]:
    problems = []
    meta = _consolidated(store)
    if meta is None:
        problems.append(".zmetadata missing or unreadable")
    else:
        problems += [f"{k} missing" for k in meta if not (store / k).exists()]
        problems += [f"array {m} not in the metadata" for m in metrics
                     if f"{m}/.zarray" not in meta]
    if not (store / DONE_DIR).is_dir():
        problems.append(f"{DONE_DIR}/ missing")
    return problems


def verify_store(store: str | os.PathLike, layout: Layout | None = None) -> Verification:
    """Re-read every marked chunk and compare it with the checksums of its completion marker.

    A truncated, corrupted or deleted chunk file, a deleted array, a marker without checksums
    (or unreadable) all count as damaged. Reads each metric once (falling back to one chunk at
    a time where the whole read fails, to name the damaged chunks)."""

    from . import manifest

    store = pathlib.Path(store)
    why = describe_husk(store)
    if why is not None:
        raise SweepError(f"STORE {str(store)!r}: {why}")
    attrs = _open_attrs(store)
    if layout is None:
        # the attributes as created where the manifest has them: damaged ones cannot misplace
        # the chunks they are checked against
        try:
            layout = Layout.from_attrs(manifest.recorded_attrs(store) or attrs)
        except (KeyError, ValueError, TypeError) as e:
            raise SweepError(f"STORE {str(store)!r}: its attributes are damaged ({type(e).__name__}"
                             f": {e}) and it has no manifest to restore them from") from None
    problems = _layout_problems(store, layout.metrics)
    if manifest.expected(store, attrs):
        problems += manifest.check(store, layout.metrics,
                                   (layout.n_cells, layout.chunks_per_cell))
    marked = {j for j in done_chunks(store) if j[0] < layout.n_cells
              and j[1] < layout.chunks_per_cell}
    allj = {(c, b) for c in range(layout.n_cells) for b in range(layout.chunks_per_cell)}
    damaged: dict = {}
    markers = {}
    for j in sorted(marked):
        body = _read_marker(store, *j)
        if body is None or not isinstance(body.get("digest"), dict):
            damaged[j] = "marker without checksums"
        else:
            markers[j] = body["digest"]
    try:
        group = _open_group(store, "r")
    except Exception as e:  # noqa: BLE001
        raise SweepError(f"STORE {str(store)!r}: Zarr metadata unreadable ({e})") from None
    for m in layout.metrics:
        try:
            arr = group[m]
        except Exception:  # noqa: BLE001 - a deleted array
            for j in markers:
                damaged.setdefault(j, f"array {m} missing")
            continue
        try:
            full = np.asarray(arr[...])
        except Exception:  # noqa: BLE001 - some chunk does not decode
            full = None
        for j, digest in markers.items():
            if j in damaged:
                continue
            region = layout.region(*j)
            try:
                v = full[region] if full is not None else np.asarray(arr[region])
            except Exception as e:  # noqa: BLE001
                damaged[j] = f"{m} unreadable ({type(e).__name__})"
                continue
            if digest.get(m) != chunk_digest(v):
                damaged[j] = f"{m} checksum mismatch"
            elif m == "diverged" and np.any(np.asarray(v) < 0):
                # the flag's fill (-1): the marker matches a chunk that was never written
                damaged[j] = "marker of a chunk never computed"
    good = set(markers) - set(damaged)
    return Verification(good, damaged, allj - good - set(damaged), problems)
