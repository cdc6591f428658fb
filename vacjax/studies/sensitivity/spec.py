"""The sensitivity study's spec (TOML): the factors — modelling assumptions, each with a stated
range and source — and the sizes of the Morris screening and the Sobol estimate.

Every check runs here, before anything is traced: an unknown key, an empty or inverted range, a
range outside the key's bounds (each end resolved into every scenario the factor applies to) or
a sample count below what a method needs is a :class:`ConfigError` naming the factor, the value
and what was expected.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import pathlib
import re
from typing import Any

from vacjax.errors import ConfigError
from vacjax.setup import config as config_lib
from vacjax.setup import schema
from vacjax.setup.scenarios import paper as ps

# Keys that are no configuration key: the sensor noise as a one-sided density (so a reading that
# samples at 1 kHz and one that samples at 100 Hz carry the same in-band noise per √Hz), applied
# to the per-instance standard deviations the paper's distribution draws (their mean, ps.FT_NOISE
# and ps.ACC_NOISE, is the nominal): σ = ρ·√(f_s/2) at sample rate f_s.
DENSITY_KEYS = {
    "sensor.ft_noise_density": ("N/√Hz", "F/T noise density on the translational axes"),
    "sensor.acc_noise_density": ("m/s²/√Hz", "accelerometer noise density"),
}
# Keys whose value selects code (a field of the compiled program's Setup): their values are
# listed as ``levels`` and each level compiles a program of its own.
STATIC_KEYS = ("metrics.transient", "sensor.accel")
# Keys of the sensor, actuator and friction models: they apply to the scenarios that have them
# (Figs. 8–18, those whose idealised reading differs); every other key applies to every scenario.
FIDELITY_PREFIXES = ("sensor.", "actuator.", "plant.friction_")
SCALES = ("linear", "log")
SECTIONS = {"study", "morris", "sobol", "factor"}
STUDY_KEYS = {"claims", "instances", "seed", "duration", "batch"}
MORRIS_KEYS = {"trajectories", "levels"}
SOBOL_KEYS = {"top", "max_factors", "samples"}
FACTOR_KEYS = {"key", "range", "levels", "scale", "relative", "source", "paper"}
MIN_TRAJECTORIES = 2  # Morris: σ of the elementary effects needs two per factor
MIN_SOBOL = 4  # Saltelli/Sobol' sequence: base samples, a power of 2
# --quick: a short smoke run of the same factors but the static ones (ranking only; CIs wide)
QUICK = dict(instances=4, duration=1.0, trajectories=4, samples=8, top=1, max_factors=3)

_INDEXED = re.compile(r"^(?P<key>[a-z_]+\.[A-Za-z_]+)(\[(?P<i>\d+)\])?$")


@dataclasses.dataclass(frozen=True)
class Factor:
    """One modelling assumption. ``key``: a configuration key, ``key[i]`` (one entry of a
    per-axis or per-joint key) or a density key; ``lo``/``hi`` its range (``levels`` instead for
    a choice or a static number); ``relative``: the value multiplies each scenario's configured
    value; ``source``: where the range comes from; ``paper``: what the paper says of it."""

    key: str
    lo: float = math.nan
    hi: float = math.nan
    levels: tuple = ()
    scale: str = "linear"
    relative: bool = False
    source: str = ""
    paper: str = "the paper gives no value"

    @property
    def base_key(self) -> str:
        return _INDEXED.match(self.key)["key"]

    @property
    def index(self) -> int | None:
        i = _INDEXED.match(self.key)["i"]
        return None if i is None else int(i)

    @property
    def discrete(self) -> bool:
        return bool(self.levels)

    @property
    def fidelity(self) -> bool:
        return self.base_key.startswith(FIDELITY_PREFIXES) or self.key in DENSITY_KEYS

    @property
    def units(self) -> str:
        if self.relative:
            return "×"
        if self.key in DENSITY_KEYS:
            return DENSITY_KEYS[self.key][0]
        field = config_lib.SCHEMA.get(self.base_key)
        return field.units if field is not None else ""

    def value(self, u: float):
        """The factor's value at ``u`` ∈ [0, 1] (a level: the ``u``-quantile's bin)."""
        if self.levels:
            return self.levels[min(int(u * len(self.levels)), len(self.levels) - 1)]
        if self.scale == "log":
            return float(math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo))))
        return float(self.lo + u * (self.hi - self.lo))

    def describe(self) -> str:
        span = (f"levels {list(self.levels)}" if self.levels
                else f"[{self.lo:g}, {self.hi:g}]{' log' if self.scale == 'log' else ''}")
        return f"{self.key} {span} {self.units}".strip()


@dataclasses.dataclass(frozen=True)
class Spec:
    factors: tuple[Factor, ...]
    claims: tuple[str, ...]
    instances: int = 16
    seed: int = 0
    duration: float = 0.0  # s, every scenario's horizon (0: as configured)
    batch: int = 1024  # rows per call of a compiled program
    trajectories: int = 10
    levels: int = 4
    top: int = 2
    max_factors: int = 5
    samples: int = 64
    quick: bool = False
    held: tuple[str, ...] = ()  # static factors a --quick run holds as shipped
    path: str = ""
    digest: str = ""  # SHA-256 of the spec file

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["factors"] = [dataclasses.asdict(f) for f in self.factors]
        return d


def _fail(where: str, value: Any, expected: str):
    raise ConfigError(f"{where} = {value!r}: expected {expected}")


def _int(where: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        _fail(where, value, f"an integer ≥ {lo}")
    return value


def load(path: str | pathlib.Path, quick: bool = False) -> Spec:
    """The spec in ``path``, checked (see the module docstring); ``quick`` shrinks its sizes to
    :data:`QUICK`."""
    text, tree = schema.read_toml(path, "spec")
    return from_tree(tree, quick=quick, path=str(path),
                     digest=hashlib.sha256(text.encode()).hexdigest())


def from_tree(tree: dict[str, Any], quick: bool = False, path: str = "",
              digest: str = "") -> Spec:
    for name in tree:
        if name not in SECTIONS:
            _fail(f"[{name}]", name, f"one of the sections {sorted(SECTIONS)}")
    study, morris, sobol = (dict(tree.get(s, {})) for s in ("study", "morris", "sobol"))
    for sec, table, keys in (("study", study, STUDY_KEYS), ("morris", morris, MORRIS_KEYS),
                             ("sobol", sobol, SOBOL_KEYS)):
        for k in table:
            if k not in keys:
                _fail(f"{sec}.{k}", table[k], f"one of the keys {sorted(keys)}")
    scored = claim_ids()
    claims = tuple(study.get("claims") or scored)
    for c in claims:
        if c not in scored:
            _fail("study.claims", c, f"claim ids among {list(scored)}")
    sizes = dict(
        instances=_int("study.instances", study.get("instances", 16), 2),
        seed=_int("study.seed", study.get("seed", 0), 0),
        batch=_int("study.batch", study.get("batch", 1024), 1),
        trajectories=_int("morris.trajectories", morris.get("trajectories", 10),
                          MIN_TRAJECTORIES),
        levels=_int("morris.levels", morris.get("levels", 4), 2),
        top=_int("sobol.top", sobol.get("top", 2), 1),
        max_factors=_int("sobol.max_factors", sobol.get("max_factors", 5), 1),
        samples=_int("sobol.samples", sobol.get("samples", 64), MIN_SOBOL),
    )
    duration = study.get("duration", 0.0)
    if isinstance(duration, bool) or not isinstance(duration, (int, float)) or duration < 0:
        _fail("study.duration", duration, "a horizon in seconds ≥ 0 (0: as configured)")
    if sizes["levels"] % 2:
        _fail("morris.levels", sizes["levels"], "an even number of grid levels (Morris 1991)")
    if sizes["samples"] & (sizes["samples"] - 1):
        _fail("sobol.samples", sizes["samples"],
              f"a power of 2 ≥ {MIN_SOBOL} (the Sobol' sequence of Saltelli's design)")
    if quick:
        sizes.update(instances=QUICK["instances"],
                     trajectories=min(sizes["trajectories"], QUICK["trajectories"]),
                     samples=min(sizes["samples"], QUICK["samples"]),
                     top=min(sizes["top"], QUICK["top"]),
                     max_factors=min(sizes["max_factors"], QUICK["max_factors"]))
        duration = QUICK["duration"]
    raw = tree.get("factor", [])
    if not isinstance(raw, list) or not raw:
        _fail("[[factor]]", raw, "at least one [[factor]] table")
    factors = tuple(_factor(i, t) for i, t in enumerate(raw))
    keys = [f.key for f in factors]
    for k in keys:
        if keys.count(k) > 1:
            _fail("factor.key", k, "each factor once")
    held: tuple[str, ...] = ()
    if quick and any(f.base_key in STATIC_KEYS for f in factors):
        # each level of a static factor compiles programs of its own, which is most of a
        # short run's time: a quick run holds them as shipped
        held = tuple(f.key for f in factors if f.base_key in STATIC_KEYS)
        factors = tuple(f for f in factors if f.base_key not in STATIC_KEYS)
        if not factors:
            _fail("[[factor]]", list(held), "a factor that is not static in a --quick run")
    spec = Spec(factors=factors, claims=claims, duration=float(duration), quick=quick,
                path=path, digest=digest, held=held, **sizes)
    check_against_scenarios(spec)
    return spec


def claim_ids() -> tuple[str, ...]:
    from vacjax.studies.paper import claims

    return tuple(claims.claim_scenarios())


def _factor(i: int, t: Any) -> Factor:
    if not isinstance(t, dict):
        _fail(f"factor[{i}]", t, "a table with key and range (or levels)")
    key = t.get("key")
    if not isinstance(key, str):
        _fail(f"factor[{i}].key", key, "a configuration key (`vacjax config --list`)")
    for k in t:
        if k not in FACTOR_KEYS:
            _fail(f"factor {key}: {k}", t[k], f"one of the keys {sorted(FACTOR_KEYS)}")
    m = _INDEXED.match(key)
    base = m["key"] if m else key
    if key not in DENSITY_KEYS and (m is None or base not in config_lib.SCHEMA):
        _fail("factor.key", key, "a configuration key (`vacjax config --list`), key[i] or one "
              f"of {sorted(DENSITY_KEYS)}")
    kind = None if key in DENSITY_KEYS else config_lib.SCHEMA[base].kind
    if m and m["i"] is not None and kind not in ("axis", "floats"):
        _fail(f"factor {key}: key", key, "an index only on a per-axis or per-joint key")
    if kind not in (None, "float", "axis", "floats", "str", "int"):
        _fail(f"factor {key}: key", key, "a numeric key or a choice (not a table or a switch)")
    scale = t.get("scale", "linear")
    if scale not in SCALES:
        _fail(f"factor {key}: scale", scale, f"one of {list(SCALES)}")
    relative = t.get("relative", False)
    if not isinstance(relative, bool):
        _fail(f"factor {key}: relative", relative, "true or false")
    text = {k: t.get(k, d) for k, d in (("source", ""), ("paper", "the paper gives no value"))}
    for k, v in text.items():
        if not isinstance(v, str):
            _fail(f"factor {key}: {k}", v, "a string")
    if "levels" in t:
        levels = t["levels"]
        if "range" in t:
            _fail(f"factor {key}: range", t["range"], "either range or levels, not both")
        if not isinstance(levels, list) or len(levels) < 2 or len(set(map(str, levels))) < 2:
            _fail(f"factor {key}: levels", levels, "a list of at least 2 distinct values")
        if kind == "str" and not all(isinstance(v, str) for v in levels):
            _fail(f"factor {key}: levels", levels, "strings (choices of the key)")
        if kind != "str" and not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                     for v in levels):
            _fail(f"factor {key}: levels", levels, "numbers")
        return Factor(key, levels=tuple(levels), scale=scale, relative=relative, **text)
    if kind == "str" or base in STATIC_KEYS:
        _fail(f"factor {key}: range", t.get("range"),
              "levels = [...] (a static choice: each level compiles a program of its own)")
    rng = t.get("range")
    if (not isinstance(rng, list) or len(rng) != 2
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in rng)):
        _fail(f"factor {key}: range", rng, "[low, high], two numbers")
    lo, hi = float(rng[0]), float(rng[1])
    if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        _fail(f"factor {key}: range", rng, "low < high (a non-empty range)")
    if scale == "log" and not lo > 0:
        _fail(f"factor {key}: range", rng, "low > 0 on a log scale")
    if (relative or key in DENSITY_KEYS) and lo < 0:
        _fail(f"factor {key}: range", rng, "values ≥ 0" + (" (a scale factor)" if relative
                                                         else " (a noise density)"))
    return Factor(key, lo, hi, scale=scale, relative=relative, **text)


# --------------------------------------------------------------------------------------------
# Applying factor values to a scenario's configuration
# --------------------------------------------------------------------------------------------


def scenarios(spec: Spec) -> list[str]:
    """The paper scenarios the spec's claims compare, in catalogue order."""
    from vacjax.studies.paper import claims

    needed = claims.claim_scenarios()
    names = {n for c in spec.claims for n in needed[c]}
    return [n for n in ps.ALL if n in names]


def experiment_like(names) -> set[str]:
    """The scenarios with a sensor, actuator and friction model (their idealised reading
    differs from the shipped one): where the fidelity factors apply."""
    from vacjax.studies.paper import readings

    cfgs = {n: config_lib.load(n) for n in names}
    return set(readings.idealised_configs(cfgs))


def base_configs(spec: Spec) -> dict[str, config_lib.Config]:
    """Each scenario's config with the spec's horizon."""
    out = {}
    for name in scenarios(spec):
        cfg = config_lib.load(name)
        if spec.duration:
            cfg = cfg.replace(**{"sim.duration": spec.duration})
        out[name] = cfg
    return out


def applies(factor: Factor, name: str, exp: set[str]) -> bool:
    return name in exp if factor.fidelity else True


def overrides(cfg: config_lib.Config, point) -> dict[str, Any]:
    """The config keys that the factor values ``point`` ((Factor, value) pairs) set on ``cfg``
    (density keys are not config keys: :func:`noise_std_scale` applies them)."""
    out: dict[str, Any] = {}
    for factor, value in point:
        key = factor.key
        if key in DENSITY_KEYS:
            continue
        base, i = factor.base_key, factor.index
        current = out.get(base, cfg[base])
        rel = factor.relative
        if isinstance(current, (tuple, list)):
            vec = list(current)
            if not vec:  # an empty per-joint list (no friction): one entry per joint
                vec = [0.0] * len(cfg["sim.q0"] or cfg.spec.q0)
            idx = range(len(vec)) if i is None else [i]
            for j in idx:
                if j >= len(vec):
                    raise ConfigError(f"factor {key}: index {j}: expected an index < {len(vec)} "
                                      f"for {base} of scenario {cfg.scenario}")
                vec[j] = vec[j] * value if rel else value
            out[base] = vec
        else:
            out[base] = _snap(base, current * value if rel and value is not None else value,
                              cfg["sim.dt"])
    return out


def _snap(key: str, value, dt: float):
    """A value the key accepts at step ``dt``: latencies in whole steps, an F/T rate whose
    period is a whole number of steps, a delay count an integer (a design point between two
    such values runs at the nearer one)."""
    if key in ("actuator.delay", "sensor.ft_delay"):
        return round(value / dt) * dt
    if key == "sensor.ft_rate_hz" and value:
        return 1.0 / (max(1, round(1.0 / (value * dt))) * dt)
    if key in config_lib.SCHEMA and config_lib.SCHEMA[key].kind == "int":
        return int(round(value))
    return value


def noise_std_scale(cfg: config_lib.Config, point) -> tuple[float, float]:
    """(F/T, accelerometer) factors on the per-instance noise stds the paper's distribution
    draws, which make their nominal the density of ``point``: σ = ρ·√(f_s/2) at sample rate
    f_s. The F/T draws already keep their density at the config's F/T rate
    (:func:`vacjax.studies.paper.run.draw_instances`); the accelerometer samples every step."""
    from vacjax.studies.paper import run as paper_run

    values = {f.key: v for f, v in point}
    ft = values.get("sensor.ft_noise_density")
    acc = values.get("sensor.acc_noise_density")
    return (1.0 if ft is None else ft / paper_run.ft_noise_density(),
            1.0 if acc is None else acc * math.sqrt(0.5 / cfg["sim.dt"]) / ps.ACC_NOISE)


def nominal_value(factor: Factor, cfg: config_lib.Config) -> Any:
    """The factor's value in ``cfg`` as shipped (1 for a relative factor)."""
    if factor.relative:
        return 1.0
    if factor.key == "sensor.ft_noise_density":
        from vacjax.studies.paper import run as paper_run

        return paper_run.ft_noise_density()
    if factor.key == "sensor.acc_noise_density":
        return ps.ACC_NOISE / math.sqrt(0.5 / cfg["sim.dt"])
    v = cfg[factor.base_key]
    if isinstance(v, tuple):
        v = v[factor.index or 0] if v else 0.0
    return v


def check_against_scenarios(spec: Spec) -> None:
    """Each factor's ends (every level) resolved into every scenario it applies to: a value the
    key refuses there is a ConfigError naming the factor."""
    cfgs = base_configs(spec)
    exp = experiment_like(cfgs)
    for f in spec.factors:
        ends = f.levels or (f.lo, f.hi)
        targets = [n for n in cfgs if applies(f, n, exp)]
        if not targets:
            _fail(f"factor {f.key}", f.key, "a factor that applies to some scenario of the "
                  f"claims {list(spec.claims)}")
        for name in targets:
            for v in ends:
                try:
                    over = overrides(cfgs[name], [(f, v)])
                    cfg = cfgs[name].replace(**over) if over else cfgs[name]
                    config_lib.check_scored(cfg)
                except ConfigError as e:
                    raise ConfigError(f"factor {f.key} = {v!r} (range end, scenario {name}): "
                                      f"{e}") from None
