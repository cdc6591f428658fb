"""Reading a store's metadata: its Zarr group, its attributes (or their consolidated copy), why a
path is not a sweep store, and the spec the store was made from."""

from __future__ import annotations

import json
import os
import pathlib

from .spec import Spec, SweepError


def _open_group(store: pathlib.Path, mode: str):
    """The store's Zarr group; quiet about ``_done/`` (not a Zarr node, by design)."""
    import warnings

    import zarr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return zarr.open_group(str(store), mode=mode, zarr_format=2)


def _consolidated(store: pathlib.Path) -> dict | None:
    """The consolidated metadata (``.zmetadata``) as JSON, or None."""
    try:
        meta = json.loads((store / ".zmetadata").read_text())["metadata"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return meta if isinstance(meta, dict) else None


def _open_attrs(store: pathlib.Path) -> dict | None:
    """The store's attributes, from ``.zattrs`` or, if that is lost, the consolidated copy."""
    try:
        return dict(json.loads((store / ".zattrs").read_text()))
    except (OSError, ValueError, TypeError):
        pass
    meta = _consolidated(store)
    if meta and isinstance(meta.get(".zattrs"), dict):
        return dict(meta[".zattrs"])
    return None


def describe_husk(store: pathlib.Path) -> str | None:
    """Why ``store`` is not a usable vacjax store (None if it is one)."""
    if not store.exists():
        return "not found"
    if not store.is_dir():
        return "is a file, not a Zarr store directory"
    attrs = _open_attrs(store)
    if attrs is None:
        if not any(store.iterdir()):
            return "is an empty directory, not a sweep store"
        return ("has no readable Zarr metadata: not a vacjax sweep store (or one whose creation "
                "was interrupted)")
    if "spec_hash" not in attrs or "spec_json" not in attrs:
        return "is a Zarr store but not a vacjax sweep store (no spec in its attributes)"
    return None


def spec_of_store(store: str | os.PathLike) -> Spec:
    """The spec a store was made from (from its attributes)."""
    store = pathlib.Path(store)
    why = describe_husk(store)
    if why is not None:
        raise SweepError(f"STORE {str(store)!r}: {why}")
    attrs = _open_attrs(store)
    spec = Spec.from_resolved(json.loads(attrs["spec_json"]), attrs.get("description", ""),
                              attrs.get("spec_toml", ""), chunk=int(attrs["chunk"]))
    if spec.spec_hash() != attrs["spec_hash"] and spec.legacy_spec_hash() != attrs["spec_hash"]:
        raise SweepError(f"STORE {str(store)!r}: its spec_json does not reproduce its spec_hash "
                         f"{attrs['spec_hash']}; the attributes are damaged")
    return spec
