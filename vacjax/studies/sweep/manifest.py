"""The store manifest: every byte of a store that the completion markers do not cover — its
Zarr metadata (group and array ``.zarray``/``.zattrs``, the consolidated ``.zmetadata``) and the
chunks of its coordinates — recorded at creation with a checksum and a copy, in
``_manifest.json``. :func:`check` names each file that went missing or changed and each stray
file or marker; :func:`restore` puts the recorded bytes back, bit for bit. The metric chunks are
covered by their completion markers (:mod:`.markers`)."""

from __future__ import annotations

import base64
import hashlib
import json
import pathlib
from typing import Iterable, Sequence

from .markers import DONE_DIR

MANIFEST = "_manifest.json"
FORMAT = 1


def _digest(data: bytes) -> str:
    return hashlib.blake2b(data, digest_size=16).hexdigest()


def _files(store: pathlib.Path) -> Iterable[str]:
    for p in sorted(store.rglob("*")):
        if p.is_file() or p.is_symlink():
            yield p.relative_to(store).as_posix()


def _kind(rel: str, metrics: Sequence[str]) -> str:
    """``marker``, ``chunk`` (a metric chunk: covered by its marker), ``manifest`` or
    ``covered`` (recorded in the manifest)."""
    parts = rel.split("/")
    if parts[0] == DONE_DIR:
        return "marker"
    if rel == MANIFEST:
        return "manifest"
    if len(parts) == 2 and parts[0] in metrics and not parts[1].startswith("."):
        return "chunk"
    return "covered"


def write(store: pathlib.Path, metrics: Sequence[str]) -> None:
    """Record every covered file of ``store`` (call once its metadata and coordinates are
    final, before any chunk is written)."""
    from vacjax import outputs

    files = {}
    for rel in _files(store):
        if _kind(rel, metrics) == "covered":
            data = (store / rel).read_bytes()
            files[rel] = {"blake2b": _digest(data), "base64": base64.b64encode(data).decode()}
    body = {"format": FORMAT, "files": files}
    body["self"] = _digest(json.dumps(files, sort_keys=True).encode())
    outputs.atomic_write_bytes(store / MANIFEST, json.dumps(body, indent=1).encode())


def read(store: pathlib.Path) -> dict | None:
    """The recorded files ``{path: {blake2b, base64}}``, or None if the manifest is missing or
    fails its own checksum."""
    try:
        body = json.loads((store / MANIFEST).read_text())
        files = body["files"]
        if body.get("self") != _digest(json.dumps(files, sort_keys=True).encode()):
            return None
        return files
    except (OSError, ValueError, KeyError, TypeError):
        return None


def recorded_attrs(store: pathlib.Path) -> dict | None:
    """The store's attributes as created (from the manifest's copy of ``.zattrs``)."""
    files = read(store)
    if not files or ".zattrs" not in files:
        return None
    try:
        return dict(json.loads(base64.b64decode(files[".zattrs"]["base64"])))
    except (ValueError, TypeError):
        return None


def expected(store: pathlib.Path, attrs: dict | None) -> bool:
    """Whether ``store`` was made with a manifest (stores made before it have none)."""
    return bool((attrs or {}).get("manifest")) or (store / MANIFEST).exists()


def check(store: pathlib.Path, metrics: Sequence[str], n_markers: tuple[int, int]) -> list[str]:
    """What differs from the manifest: covered files missing or changed, files the store never
    had, and entries of ``_done/`` that name no chunk of the grid (``n_markers``: cells, chunks
    per cell)."""
    problems = []
    files = read(store)
    if files is None:
        problems.append(f"{MANIFEST} missing or damaged (the metadata cannot be checked)")
    else:
        for rel, rec in files.items():
            p = store / rel
            if not p.is_file():
                problems.append(f"{rel} missing")
            elif p.is_symlink() or _digest(p.read_bytes()) != rec["blake2b"]:
                problems.append(f"{rel} changed")
        for rel in _files(store):
            if _kind(rel, metrics) == "covered" and rel not in files:
                problems.append(f"stray file {rel}")
    problems += [f"stray marker {name}" for name in stray_markers(store, *n_markers)]
    return problems


def stray_markers(store: pathlib.Path, n_cells: int, per_cell: int) -> list[str]:
    """Entries of ``_done/`` that are not the marker of a chunk of the grid (temporary files of
    a killed marker write excepted)."""
    d = store / DONE_DIR
    if not d.is_dir():
        return []
    out = []
    for p in sorted(d.iterdir()):
        if ".tmp-" in p.name:
            continue
        a, _, b = p.name.partition("-")
        if not (a.isdigit() and b.isdigit() and int(a) < n_cells and int(b) < per_cell
                and p.is_file()):
            out.append(p.name)
    return out


def restore(store: pathlib.Path, n_markers: tuple[int, int] | None = None) -> list[str]:
    """Put back every covered file that is missing or changed, from the manifest's copy (bit for
    bit), and remove stray markers. Returns what was done; raises nothing — what cannot be
    restored is left for :func:`check` to report."""
    import shutil

    from vacjax import outputs

    fixes = []
    files = read(store)
    if files is not None:
        for rel, rec in files.items():
            p = store / rel
            if p.is_file() and not p.is_symlink() and _digest(p.read_bytes()) == rec["blake2b"]:
                continue
            if p.is_symlink() or p.is_dir():
                shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
            outputs.atomic_write_bytes(p, base64.b64decode(rec["base64"]))
            fixes.append(f"restored {rel} from {MANIFEST}")
    if n_markers is not None:
        for name in stray_markers(store, *n_markers):
            p = store / DONE_DIR / name
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
            fixes.append(f"removed stray marker {DONE_DIR}/{name}")
    return fixes
