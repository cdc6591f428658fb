"""The fingerprint of a store: what determines its bits besides the spec (resolved configs,
sources, versions, device — on a CPU its processor too —, dynamics path, chunk and program
sizes, XLA flags, device count)."""

from __future__ import annotations

import hashlib
import json
import os
from typing import Any, Mapping

from .plan import Plan


# Fields of the fingerprint that determine a store's bits; a resume under other values would
# mix differently computed chunks. The rest of the fingerprint is recorded for provenance.
FINGERPRINT_KEYS = ("spec", "config", "vacjax_source", "jax", "jaxlib", "mujoco",
                    "mujoco-mjx", "device", "cpu", "x64", "dynamics", "chunk", "width", "lanes",
                    "xla_flags", "devices", "files")
# Keys that enter the id only when present (a store from before they existed keeps its id).
OPTIONAL_KEYS = ("files",)


def fingerprint(plan: Plan) -> dict:
    """What determines the bits of a store besides the spec: the resolved config of every cell
    (so a changed default shows), the package sources, the JAX / MuJoCo versions, the device
    kind (and on a CPU the processor), float width, the dynamics path of each model, the chunk
    and program sizes, the XLA flags and how many devices share each call."""
    import jax

    from vacjax import provenance
    from vacjax.plant import dynamics as plant_lib
    from vacjax.plant import own

    v = provenance.versions()
    dev = jax.local_devices()[0]
    configs = json.dumps([c.raw for c in plan.configs], sort_keys=True, default=str)
    # by the resolved spec, never by name: a user's arm is a file (its name is only the stem)
    paths = sorted({
        f"{s.model}:{'mjx' if plant_lib.load_plant(s.model_spec or s.model).chain is None else 'chain'}"
        for s in plan.setups})
    files = {}
    for c in plan.configs:
        rec = own.input_files(c.spec, c["force.file"] if c["force.profile"] == "file" else "")
        for kind, f in rec.items():
            if f is not None and (c.spec.source or kind != "model"):
                files[f"{kind}:{f['path']}"] = f["sha256"]
    return {
        "spec": plan.spec.spec_hash(),
        "config": hashlib.sha256(configs.encode()).hexdigest()[:16],
        "vacjax": v.get("vacjax", ""),
        "vacjax_source": provenance.source_digest(),
        "commit": provenance.commit(),
        "jax": v.get("jax", ""), "jaxlib": v.get("jaxlib", ""),
        "mujoco": v.get("mujoco", ""), "mujoco-mjx": v.get("mujoco-mjx", ""),
        "device": f"{dev.platform}:{getattr(dev, 'device_kind', dev.platform)}",
        # XLA:CPU compiles for the host's instruction set: another processor, other rounding
        "cpu": provenance.host_cpu() if dev.platform == "cpu" else None,
        "x64": bool(jax.config.jax_enable_x64),
        "dynamics": paths,
        "chunk": plan.chunk,
        "width": plan.width,
        "lanes": plan.lanes,
        "call_batch": plan.call_batch,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        # how many devices share each call: a 7-DoF chattering cell's last bit follows it, and
        # JAX_NUM_CPU_DEVICES sets it without showing in XLA_FLAGS
        "devices": plan.n_devices,
        # a user's arm file and a recorded force file by content: an edited file is another
        # store (absent for shipped models and built-in profiles, so their ids are unchanged)
        **({"files": dict(sorted(files.items()))} if files else {}),
    }


def fingerprint_id(fp: Mapping[str, Any]) -> str:
    text = json.dumps({k: fp.get(k) for k in FINGERPRINT_KEYS
                       if k not in OPTIONAL_KEYS or fp.get(k)}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]
