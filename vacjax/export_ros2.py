"""``vacjax export-ros2``: the admittance part of a configuration as parameters of ros2_control's
``admittance_controller`` (ros2_controllers), YAML for ``--params-file``.

What maps: the joints, the task site's body as the kinematics tip, per Cartesian axis the
selection (task axes of the model), the desired inertia M_d → ``admittance.mass``, the stiffness
(K_c in human-following, 0 in human-leading) → ``admittance.stiffness``, and the damping at rest
D₀ = f_n / ẋ_min (eq. 2 at low speed) → ``admittance.damping_ratio`` ζ = D₀ / (2√(M K)).

What has no counterpart (listed in the file's header): the variable damping law itself (eq. 2,
the power envelope eq. 4–5: ros2 damping is constant), the stiffness growth γ and the passivity
limit μ, ε (eq. 3, 6), the whole sliding-mode inner loop (surface, gains, boundary layer, AFC,
filters: ros2 sends the admittance's joint references to a position/velocity interface), and in
human-leading mode the damping itself: ros2 computes D = 2ζ√(M K), which is 0 at K = 0, so the
exported ζ is only meaningful once a stiffness is set.
"""

from __future__ import annotations

import math
import pathlib
import sys

import yaml

from vacjax.plant import models
from vacjax.setup import config as config_lib

CARTESIAN = ("x", "y", "z", "rx", "ry", "rz")
UNMAPPED = (
    "variable damping D = f_n/max(|xdot|, xdot_min) and the power envelope (eq. 2, 4-5): "
    "ros2 damping is constant (exported: the damping at rest D0 = f_n/xdot_min)",
    "stiffness growth gamma and the passivity limit mu, eps (eq. 3, 6)",
    "the sliding-mode inner loop (surface, gains K, phi, lambda, bounds, AFC, filters)",
    "human-leading damping: ros2 uses D = 2*zeta*sqrt(M*K), 0 when stiffness is 0",
    "the human force profile, sensor noise and model error of the simulation",
)


# The shipped planar abstractions: gen3_planar3 is the real Gen3 with joints 2, 3, 5, 7 held at
# the planar posture (scenarios/spatial.py: planar_posture), so a controller on the real arm
# drives all seven joints with the planar task's axes selected; planar2 is no real arm.
FULL_ARM = {"gen3_planar3": "gen3"}
G = 9.81  # m/s², the tool's weight


def _base_link(mj) -> str:
    """The body the first joint hangs from: the KDL chain's base must lie above joint 1. The
    shipped MJCF hang joint 1 from the world, which Kinova's description calls base_link."""
    parent = int(mj.body_parentid[mj.jnt_bodyid[0]])
    return mj.body(parent).name if parent else "base_link"


def to_ros2_params(cfg: config_lib.Config, controller: str = "admittance_controller") -> dict:
    """The ``{controller: {"ros__parameters": …}}`` mapping of a config (see module docstring)."""
    spec = cfg.spec
    if not spec.source and spec.name == "planar2":
        raise config_lib.ConfigError(
            "sim.model = 'planar2': a 2-link textbook arm with no real counterpart; expected "
            "gen3, gen3_planar3 (exported as the full Gen3) or a user's arm file")
    arm = models.MODEL_SPECS[FULL_ARM[spec.name]] if spec.name in FULL_ARM and not spec.source \
        else spec
    mj = models.load_mj_model(arm)
    index = {a: i for i, a in enumerate(spec.axes)}
    following = cfg["sim.mode"] == "following"
    mass, stiffness, zeta, selected, d0 = [], [], [], [], []
    for a in CARTESIAN:
        i = index.get(a)
        if i is None:  # not a task axis of this model: unselected, neutral values
            selected.append(False)
            mass.append(1.0), stiffness.append(0.0), zeta.append(1.0), d0.append(0.0)
            continue
        M = float(cfg["admittance.M"][i])
        K = float(cfg["admittance.K_c"][i]) if following else 0.0
        D0 = float(cfg["admittance.f_n"][i]) / float(cfg["admittance.xdot_min"][i])
        selected.append(True)
        mass.append(M), stiffness.append(K), d0.append(D0)
        zeta.append(D0 / (2.0 * math.sqrt(M * K)) if K > 0 else 1.0)
    sid = mj.site(arm.site).id
    site_body = mj.body(int(mj.site_bodyid[sid])).name
    base = (models.load_report(spec.source, spec.site, spec.payload).base_link if spec.source
            else _base_link(mj))
    joints = [mj.joint(j).name or f"joint_{j + 1}" for j in range(mj.njnt)]
    payload = float(cfg["model.payload"]) if spec.source else 0.0
    params = {
        "joints": joints,
        "command_interfaces": ["position"],
        "state_interfaces": ["position", "velocity"],
        "chainable_command_interfaces": ["position", "velocity"],
        "kinematics": {
            "plugin_name": "kinematics_interface_kdl/KinematicsInterfaceKDL",
            "plugin_package": "kinematics_interface",
            "base": base,
            "tip": site_body,
            # DLS damping of the Jacobian inverse: vacjax's k at zero manipulability
            "alpha": float(cfg["plant.dls_damping"]),
        },
        "ft_sensor": {"name": "ft_sensor", "frame": {"id": site_body},
                      "filter_coefficient": float(cfg["controller.ft_filter_coefficient"])},
        "control": {"frame": {"id": base}},
        "fixed_world_frame": {"frame": {"id": base}},
        # the tool below the sensor: vacjax's payload at the site (in the site body's frame)
        "gravity_compensation": {"frame": {"id": site_body}, "CoG": {
            "pos": [float(x) for x in (mj.site_pos[sid] if payload else (0.0, 0.0, 0.0))],
            "force": payload * G}},
        "admittance": {
            "selected_axes": selected,
            "mass": mass,
            "damping_ratio": zeta,
            "stiffness": stiffness,
        },
        "enable_parameter_update_without_reactivation": False,
    }
    return {controller: {"ros__parameters": params}, "_vacjax_damping_at_rest": d0}


def dumps(cfg: config_lib.Config, controller: str = "admittance_controller") -> str:
    """The YAML text: a header naming the source and what has no counterpart, then the params."""
    tree = to_ros2_params(cfg, controller)
    d0 = tree.pop("_vacjax_damping_at_rest")
    full = FULL_ARM.get(cfg.spec.name) if not cfg.spec.source else None
    head = [
        f"# ros2_control {controller} parameters exported by vacjax from scenario "
        f"{cfg.scenario!r}, model {cfg['sim.model']!r} ({cfg['sim.mode']}).",
        "# Axes x y z rx ry rz; units N*s^2/m (kg) | kg*m^2, N/m | N*m/rad.",
        f"# vacjax damping at rest D0 = f_n/xdot_min per axis: {[round(v, 6) for v in d0]}",
        *([f"# {cfg.spec.name} is {full} with the other joints held at the planar posture: "
           f"exported for the full {full} (its joints, base and tip), the planar axes "
           f"selected"] if full else []),
        "# WARNING: in human-leading mode ros2's damping D = 2*zeta*sqrt(M*K) is 0 (K = 0): "
        "set a stiffness or expect an undamped admittance",
        "# No counterpart in admittance_controller:",
        *[f"#  - {line}" for line in UNMAPPED],
    ]
    return "\n".join(head) + "\n" + yaml.safe_dump(tree, sort_keys=False)


def register(sub) -> None:
    from vacjax.simulate import DEFAULT_SCENARIO, add_config_args

    p = sub.add_parser("export-ros2", help="write the admittance as ros2_control "
                       "admittance_controller parameters (YAML)")
    add_config_args(p, DEFAULT_SCENARIO)
    p.add_argument("--out", default="-", help="output YAML file (default: stdout)")
    p.add_argument("--controller", default="admittance_controller",
                   help="controller name (the YAML's top-level key)")
    p.set_defaults(func=main)


def main(args) -> int:
    from vacjax import outputs

    if args.out != "-":  # a YAML file, checked before the config is read
        outputs.check_file(args.out, (".yaml", ".yml"), "--out")
    cfg = config_lib.load(args.scenario, tuple(args.config), tuple(args.set))
    text = dumps(cfg, args.controller)
    if cfg["sim.mode"] == "leading":
        print("vacjax export-ros2: warning: human-leading: ros2's admittance damping "
              "D = 2*zeta*sqrt(M*K) is 0 at stiffness 0 (vacjax's damping at rest is in the "
              "header)", file=sys.stderr)
    if args.out == "-":
        sys.stdout.write(text)
    else:
        outputs.atomic_write_bytes(pathlib.Path(args.out), text.encode())
        print(f"vacjax export-ros2: wrote {args.out}", file=sys.stderr)
    return 0
