"""The Zarr store: its attributes and CF metadata, created atomically, checked before a resume,
its lost metadata repaired, its size on disk, and opened as an xarray Dataset."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import sys
import time
from typing import Any

import numpy as np

from vacjax import cf
from vacjax.setup import config as config_lib
from vacjax.sim import metrics as met

from . import manifest
from .fingerprints import FINGERPRINT_KEYS, fingerprint, fingerprint_id
from .markers import DONE_DIR
from .metadata import _consolidated, _open_attrs, _open_group, describe_husk
from .plan import Plan
from .spec import SweepError, _plain
from .verify import verify_store


FLAG_METRICS = ("diverged", "limit_cycle")  # 0/1 per instance: stored as int8 (CF flag)


def axis_units(key: str | None) -> str:
    """Units of a config key, from the text after the last comma of its schema doc."""
    if key is None or key not in config_lib.SCHEMA:
        return ""
    if config_lib.SCHEMA[key].units:
        return config_lib.SCHEMA[key].units
    doc = config_lib.SCHEMA[key].doc
    if "," in doc:
        tail = doc.rsplit(",", 1)[1].strip()
        if len(tail) <= 12 and " " not in tail.replace("N m", "N·m"):
            return tail
    return ""


def _store_attrs(plan: Plan, fp: dict) -> dict:
    from vacjax import provenance

    spec = plan.spec
    prov = provenance.provenance()
    return {
        "Conventions": cf.CONVENTIONS,
        "title": f"vacjax sweep {spec.name}",
        "git_commit": (prov["git"] or {}).get("commit", ""),
        "description": spec.description,
        "spec_hash": spec.spec_hash(),
        "spec_json": json.dumps(spec.resolved(), indent=1, default=str),
        "spec_toml": spec.source,
        "base_config_toml": plan.configs[0].to_toml(),
        "seed": spec.seed,
        "instances": spec.instances,
        "chunk": plan.chunk,
        "batch": plan.call_batch,
        "scenario": spec.scenario or "",
        "axes": json.dumps([a.name for a in spec.axes]),
        "setups": json.dumps([dataclasses.asdict(s) for s in plan.setups], default=str),
        "provenance": json.dumps(prov),
        "fingerprint": json.dumps(fp),
        "fingerprint_id": fingerprint_id(fp),
        "device": prov["device"],
        "vacjax_version": prov["versions"].get("vacjax", ""),
        "jax_version": prov["versions"].get("jax", ""),
        "mujoco_version": prov["versions"].get("mujoco", ""),
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "instance_key": "randomize.instance_key(seed, cell, instance): cell is the C-order "
                        "flat index over the axes",
        "manifest": manifest.MANIFEST,  # checksums and copies of the metadata and coordinates
    }


def check_store(store: pathlib.Path, plan: Plan, fp: dict | None = None,
                force_resume: bool = False, log=None) -> bool:
    """True if a store for this spec exists (resume), False if there is none; refuses a store
    of another spec, another chunk size, one written under another fingerprint (unless
    ``force_resume``), or a path that is not a sweep store."""
    log = sys.stderr if log is None else log
    if not store.exists():
        return False
    if store.is_dir() and not any(store.iterdir()):
        return False
    why = describe_husk(store)
    if why is not None:
        raise SweepError(f"--out {str(store)!r}: {why}; refusing to overwrite it (choose another "
                         f"--out)")
    attrs = _open_attrs(store)
    if attrs["spec_hash"] not in (plan.spec.spec_hash(), plan.spec.legacy_spec_hash()):
        raise SweepError(
            f"--out {str(store)!r}: holds a sweep of another spec (spec_hash "
            f"{attrs['spec_hash']} ≠ {plan.spec.spec_hash()} of this one); refusing to "
            f"overwrite or mix results (choose another --out, or rerun the spec that made it)"
        )
    if int(attrs["chunk"]) != plan.chunk:
        raise SweepError(
            f"--chunk {plan.chunk}: the store {str(store)!r} was written with chunk "
            f"{attrs['chunk']}; resume with the same chunk size (or omit --chunk)"
        )
    if fp is not None:
        try:
            old = json.loads(attrs.get("fingerprint") or "null")
        except ValueError:
            old = None
        if old is None:
            print(f"vacjax sweep: {str(store)!r} records no fingerprint (an older store); "
                  f"cannot check that this resume computes as the first run did", file=log)
        else:
            diff = [f"{k} {old.get(k)!r} → {fp.get(k)!r}" for k in FINGERPRINT_KEYS
                    if old.get(k) != fp.get(k)]
            if diff and not force_resume:
                raise SweepError(
                    f"--out {str(store)!r}: was written under another setup ({'; '.join(diff)}); "
                    f"resuming would mix differently computed chunks. Resume where it was made, "
                    f"choose another --out, or pass --force-resume to mix them knowingly")
            if diff:
                print(f"vacjax sweep: --force-resume: new chunks computed under "
                      f"{'; '.join(diff)} (their markers record fingerprint "
                      f"{fingerprint_id(fp)})", file=log)
    return True


def create_store(store: pathlib.Path, plan: Plan, fp: dict | None = None) -> None:
    """An empty (NaN) store with coordinates, units and attrs, built in a hidden sibling and
    renamed into place: a kill leaves no store or a complete empty one. The metric arrays are
    created as metadata only (their NaN fill is implicit), so a large grid costs no memory."""
    import warnings

    import xarray as xr
    import zarr

    from vacjax import outputs

    spec = plan.spec
    fp = fingerprint(plan) if fp is None else fp
    dims = tuple(a.name for a in spec.axes) + ("instance",)
    shape = spec.shape + (spec.instances,)
    coords: dict[str, Any] = {}
    for a in spec.axes:
        # a string coordinate has no units; a numeric one without units is dimensionless
        units = {} if a.categorical else {"units": cf.udunits(axis_units(a.key))}
        attrs = {**units, "long_name": a.key or a.name,
                 "kind": "categorical" if a.categorical else "numeric"}
        if a.key is None:
            attrs["variants"] = json.dumps([_plain(o) for o in a.overrides])
        vals = np.array(a.values, dtype=str if a.categorical else float)
        coords[a.name] = (a.name, vals, attrs)
    coords["instance"] = ("instance", np.arange(spec.instances), {"long_name": "instance index"})
    n_rows = plan.configs[0].spec.n
    rows = lambda m: m in met.ROW_METRIC_NAMES  # (..., instance, row): one value per task row
    if any(rows(m) for m in spec.metrics):
        coords["row"] = ("row", np.array(plan.configs[0].spec.axes, dtype=str),
                         {"long_name": "task row"})
    ds = xr.Dataset(coords=coords, attrs=_store_attrs(plan, fp))
    chunks = (1,) * len(spec.axes) + (min(plan.chunk, spec.instances),)
    store = store.absolute()
    tmp = store.parent / f".{store.name}.tmp-{os.getpid()}"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds.to_zarr(str(tmp), mode="w-", zarr_format=2, consolidated=False)
            group = zarr.open_group(str(tmp), mode="r+", zarr_format=2)
            for m in spec.metrics:
                if m in FLAG_METRICS:  # int8, fill -1: xarray reads "not computed" back as NaN
                    group.create_array(
                        m, shape=shape, chunks=chunks, dtype="int8", fill_value=-1,
                        attributes={"_ARRAY_DIMENSIONS": list(dims), **cf.flag_attrs(m),
                                    "long_name": m})
                else:
                    extra = (n_rows,) * rows(m)
                    group.create_array(
                        m, shape=shape + extra, chunks=chunks + extra, dtype="float32",
                        fill_value=np.nan,
                        attributes={"_ARRAY_DIMENSIONS": list(dims) + ["row"] * rows(m),
                                    "units": cf.udunits(met.UNITS[m]), "long_name": m})
            zarr.consolidate_metadata(str(tmp), zarr_format=2)
        (tmp / DONE_DIR).mkdir()
        manifest.write(tmp, spec.metrics)
        if store.is_dir():
            store.rmdir()  # an empty directory (check_store): replace it
        os.rename(tmp, store)
        outputs._fsync_dir(store.parent)
    except BaseException:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
        raise


def repair_layout(store: pathlib.Path, plan: Plan | None = None) -> list[str]:
    """Put back lost metadata files from the consolidated copy (``.zmetadata``) or rebuild that
    copy from the files, recreate ``_done/``, and rewrite coordinates that no longer read back
    as the spec's. Returns what was repaired (empty: nothing was wrong)."""
    import zarr

    # the manifest first: it holds every metadata file and coordinate as created, bit for bit
    fixes = manifest.restore(store, None if plan is None else
                             (plan.layout.n_cells, plan.layout.chunks_per_cell))
    meta = _consolidated(store)
    if meta is None:
        if (store / ".zattrs").exists() and (store / ".zgroup").exists():
            zarr.consolidate_metadata(str(store), zarr_format=2)
            fixes.append("rebuilt .zmetadata from the metadata files")
            meta = _consolidated(store)
        if meta is None:
            raise SweepError(f"--out {str(store)!r}: no Zarr metadata left to repair from; "
                             f"not a usable sweep store (choose another --out)")
    for key, content in meta.items():
        path = store / key
        if not path.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(content, indent=4))
            fixes.append(f"restored {key}")
    if not (store / DONE_DIR).is_dir():
        (store / DONE_DIR).mkdir()
        fixes.append(f"recreated {DONE_DIR}/ (every chunk will be recomputed)")
    if plan is not None:
        group = _open_group(store, "r+")
        expected = {a.name: np.array(a.values, dtype=str if a.categorical else float)
                    for a in plan.spec.axes}
        expected["instance"] = np.arange(plan.spec.instances)
        for name, want in expected.items():
            try:
                ok = np.array_equal(np.asarray(group[name][...]).astype(want.dtype), want)
            except Exception:  # noqa: BLE001 - a damaged coordinate chunk reads as an error
                ok = False
            if not ok:
                group[name][...] = want
                fixes.append(f"rewrote coordinate {name}")
    return fixes


def _free_mb(where: str = ".") -> float:
    import shutil

    return shutil.disk_usage(where).free / 2**20


def store_bytes(plan: Plan) -> int:
    """Upper bound of the store's size on disk (uncompressed float32 metrics)."""
    return plan.spec.n_cells * plan.spec.instances * len(plan.spec.metrics) * 4


def _check_disk(store: pathlib.Path, plan: Plan) -> None:
    import shutil

    anc = store.absolute()
    while not anc.exists():
        anc = anc.parent
    free = shutil.disk_usage(anc).free
    need = store_bytes(plan)
    if need > free:
        raise SweepError(
            f"sweep.instances = {plan.spec.instances}: the store needs up to {need / 2**20:.3g} MB "
            f"({plan.spec.n_cells} cells × {plan.spec.instances} instances × "
            f"{len(plan.spec.metrics)} metrics × 4 B), more than the {free / 2**20:.3g} MB free "
            f"at {str(anc)!r}")


def open_store(store: str | os.PathLike, verify: bool = False):
    """The store as an xarray Dataset (plain ``xarray.open_zarr``); with ``verify``, refuse a
    store that fails :func:`verify_store`."""
    import xarray as xr

    if verify:
        ver = verify_store(store)
        if not ver.ok:
            raise SweepError(f"STORE {str(store)!r} fails verification: {ver.summary()}")
    return xr.open_zarr(str(store))
