"""``vacjax arm ARM``: what vacjax reads from an arm file (MJCF or URDF) and whether every command
can run on it — chain joints, task site, link masses, torque limits and their source, the
task-space inertia and manipulability at the posture, the kinematics path, the δ bounds it would
size, and what loading skipped or held."""

from __future__ import annotations

import json
import sys

import mujoco
import numpy as np

COMMANDS = ("simulate", "sweep", "report", "heatmap", "verify", "tune", "compare", "export-ros2")


def describe(arm: str, site: str = "handle", task: str = "spatial", q0=(), payload=0.0,
             scenario: str | None = None) -> dict:
    """The facts ``vacjax arm`` prints, as a JSON-ready mapping (ConfigError on a bad file)."""
    from vacjax.plant import chain as chain_lib
    from vacjax.plant import models, own
    from vacjax.setup import config as config_lib

    overrides = {"sim.model": arm, "model.site": site, "model.task": task,
                 "model.q0": list(q0), "model.payload": payload}
    cfg = config_lib.load(scenario, (), overrides)
    spec = cfg.spec
    mj = models.load_mj_model(spec)
    report = models.load_report(spec.source, spec.site, spec.payload)
    facts = cfg.facts
    sid = mj.site(spec.site).id
    q = np.asarray(cfg["sim.q0"] or spec.q0, float)
    d = mujoco.MjData(mj)
    Hw, _, _ = own._task_terms(mj, d, spec, q, np.zeros(mj.nv), np.zeros(spec.n))
    jp, jr = np.zeros((3, mj.nv)), np.zeros((3, mj.nv))
    mujoco.mj_jacSite(mj, d, jp, jr, sid)
    J = np.vstack([jp, jr])[list(spec.rows)]
    manip = float(np.sqrt(max(np.linalg.det(J @ J.T), 0.0)))
    chain = chain_lib.from_model(mj, sid)
    path = ("chain (serial hinge chain, fixed links fused: the unrolled fast path)"
            if chain is not None else
            "MJX (not a serial hinge chain: a branch, several joints on one body or a mocap "
            "body; the general pipeline)")
    problems = []
    if manip < 1e-6:
        problems.append(f"the posture {q.round(4).tolist()} is singular (manipulability "
                        f"{manip:.2g}): set model.q0")
    if not any(facts.torque_limits):
        problems.append("no torque limits in the file (no saturation is simulated)")
    runs = {c: "yes" for c in COMMANDS}
    if problems and manip < 1e-6:
        runs = {c: "no: singular posture" for c in COMMANDS}
    return {
        "file": spec.source,
        "task": {"axes": list(spec.axes), "dynamics": spec.dynamics},
        "base_link": report.base_link,
        "chain_joints": list(report.chain_joints),
        "held_joints": list(report.held),
        "site": {"name": spec.site, "body": mj.body(int(mj.site_bodyid[sid])).name,
                 "available": [mj.site(i).name for i in range(mj.nsite) if mj.site(i).name]},
        "link_masses_kg": {mj.body(b).name: float(m) for b, m in
                           zip(facts.link_bodies, facts.nominal_masses)},
        "torque_limits_Nm": dict(zip(report.chain_joints, facts.torque_limits)),
        "torque_limit_sources": dict(zip(report.chain_joints, report.limit_sources)),
        "posture": q.tolist(),
        "task_inertia": np.round(Hw, 6).tolist(),
        "manipulability": manip,
        "kinematics": path,
        "suggested_bounds": (cfg.arm or {}).get("chosen", {}).get("bounds"),
        "load_notes": report.lines(),
        "problems": problems,
        "commands": runs,
    }


def register(sub) -> None:
    p = sub.add_parser("arm", help="what vacjax reads from an MJCF/URDF arm file, and whether "
                       "every command can run on it")
    p.add_argument("arm", help="MJCF (.xml) or URDF (.urdf) file")
    p.add_argument("--site", default="handle", help="task site or body (model.site)")
    p.add_argument("--task", default="spatial", choices=("spatial", "planar"),
                   help="model.task")
    p.add_argument("--q0", default="", help="posture, comma-separated rad (model.q0; default: "
                   "the file's home keyframe)")
    p.add_argument("--payload", type=float, default=0.0, help="model.payload, kg")
    p.add_argument("--scenario", default=None, help="scenario whose speeds size the bounds")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=main)


def main(args) -> int:
    from vacjax.errors import ConfigError

    try:
        q0 = tuple(float(x) for x in args.q0.split(",")) if args.q0.strip() else ()
    except ValueError:
        raise ConfigError(f"--q0 {args.q0!r}: expected comma-separated joint angles") from None
    info = describe(args.arm, args.site, args.task, q0, args.payload, args.scenario)
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    w = sys.stdout.write
    w(f"arm {info['file']}\n")
    w(f"  task            {' '.join(info['task']['axes'])} ({info['task']['dynamics']} form)\n")
    w(f"  base link       {info['base_link']}\n")
    w(f"  chain joints    {', '.join(info['chain_joints'])}\n")
    if info["held_joints"]:
        w(f"  held rigid      {', '.join(info['held_joints'])}\n")
    s = info["site"]
    w(f"  site            {s['name']} on {s['body']} (sites: {', '.join(s['available'])})\n")
    w("  link masses     " + ", ".join(f"{k} {v:.4g}" for k, v in
                                        info["link_masses_kg"].items()) + " kg\n")
    w("  torque limits   " + ", ".join(f"{k} {v:g}" for k, v in
                                        info["torque_limits_Nm"].items())
      + f" N·m ({' / '.join(sorted(set(info['torque_limit_sources'].values())))})\n")
    w(f"  posture         {np.round(info['posture'], 4).tolist()}\n")
    Hw = np.asarray(info["task_inertia"])
    w(f"  task inertia    diag {np.round(np.diag(Hw), 4).tolist()} (kg | kg·m²)\n")
    w(f"  manipulability  {info['manipulability']:.4g}\n")
    w(f"  kinematics      {info['kinematics']}\n")
    b = info["suggested_bounds"]
    if b:
        w(f"  bounds          δ_H {b['delta_H']}, δ_S {b['delta_S']}, δ_G {b['delta_G']} "
          f"(sized for {b['sized_for']}; {b['postures']}; margin ×{b['margin']})\n")
    for line in info["load_notes"]:
        w(f"  note            {line.split(': ', 1)[1]}\n")
    for p in info["problems"]:
        w(f"  problem         {p}\n")
    w("  commands        " + ", ".join(f"{c}: {v}" for c, v in info["commands"].items()) + "\n")
    return 0
