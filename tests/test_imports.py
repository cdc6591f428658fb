"""The package's import graph has no cycles, and every module imports first in a fresh
interpreter (a cycle that only bites for one entry point shows up there)."""

from __future__ import annotations

import ast
import pathlib
import subprocess
import sys

import vacjax

ROOT = pathlib.Path(vacjax.__file__).parent


def _module_name(path: pathlib.Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = sorted(_module_name(p) for p in ROOT.rglob("*.py"))


def _imports(path: pathlib.Path, name: str) -> set[str]:
    """vacjax modules that ``path`` imports anywhere (module level or inside functions)."""
    tree = ast.parse(path.read_text())
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            for a in node.names:  # `from pkg import mod` imports pkg.mod when it is a module
                sub = f"{base}.{a.name}"
                out.add(sub if sub in MODULES else base)
    return {m for m in out if m in MODULES and m != name}


def test_import_graph_is_acyclic():
    graph = {_module_name(p): _imports(p, _module_name(p)) for p in ROOT.rglob("*.py")}
    state: dict[str, int] = {}

    def visit(m, stack):
        state[m] = 1
        for d in sorted(graph[m]):
            if state.get(d) == 1:
                raise AssertionError("import cycle: " + " → ".join(stack[stack.index(d):] + [d]))
            if d not in state:
                visit(d, stack + [d])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])


def _run_fresh(code: str) -> None:
    """Run ``code`` in a fresh interpreter; fail with its output unless it exits 0."""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=ROOT.parent)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_every_module_imports_first():
    code = (
        "import importlib, sys\n"
        f"mods = {MODULES!r}\n"
        "bad = []\n"
        "for m in mods:\n"
        "    for k in [k for k in sys.modules if k == 'vacjax' or k.startswith('vacjax.')]:\n"
        "        del sys.modules[k]\n"
        "    try:\n"
        "        importlib.import_module(m)\n"
        "    except Exception as e:\n"
        "        bad.append(f'{m}: {type(e).__name__}: {e}')\n"
        "print('\\n'.join(bad))\n"
        "sys.exit(1 if bad else 0)\n"
    )
    _run_fresh(code)


def test_package_and_gallery_import_without_jax():
    # the processes that draw the paper's gallery unpickle Results and Configs: they must start
    # without JAX or MJX (seconds each on a laptop), and `import vacjax` stays light
    code = ("import sys, vacjax, vacjax.studies.paper.gallery, vacjax.studies.paper.result, "
            "vacjax.setup.config\n"
            "heavy = sorted(m for m in ('jax', 'jaxlib', 'mujoco.mjx') if m in sys.modules)\n"
            "print(heavy)\n"
            "sys.exit(1 if heavy else 0)\n")
    _run_fresh(code)


def test_lazy_public_api_resolves():
    code = ("import vacjax\n"
            "assert vacjax.load_config('paper-fig9')['sim.model'] == 'gen3_planar3'\n"
            "assert callable(vacjax.simulate_batch) and callable(vacjax.step)\n"
            "assert set(vacjax.__all__) <= set(dir(vacjax))\n"
            "assert callable(vacjax.plant.models.model_path)  # submodules resolve too\n"

            "from vacjax.studies import paper\n"
            "assert callable(paper.claims.build_claims) and paper.QUICK_INSTANCES > 0\n"
            "try:\n    vacjax.nope\nexcept AttributeError as e:\n    assert 'nope' in str(e)\n"
            "else:\n    raise SystemExit('no AttributeError')\n")
    _run_fresh(code)


# The floors of the package, bottom first: a module imports only from its own floor or below
# (module level or inside a function). A module is on the floor of its longest listed prefix.
FLOORS = (
    ("vacjax.errors", "vacjax.choices", "vacjax.xla_flags", "vacjax.cf", "vacjax.provenance"),
    ("vacjax.plant",),
    ("vacjax.control",),
    # what the types hold: force profiles, the human and the surface, the sensor and actuator
    # models' states
    ("vacjax.sim.forces", "vacjax.sim.environment", "vacjax.sim.human", "vacjax.sim.actuator",
     "vacjax.sim.guard", "vacjax.sim.reduce", "vacjax.sim.sensing", "vacjax.sim.interaction"),
    ("vacjax.types",),
    ("vacjax.sim", "vacjax.api", "vacjax.compile_progress"),
    ("vacjax.setup",),
    ("vacjax.outputs",),
    ("vacjax.studies", "vacjax.bench", "vacjax.experimental", "vacjax.simulate",
     "vacjax.export_ros2", "vacjax.docs", "vacjax.arm"),
    ("vacjax.cli", "vacjax.__main__", "vacjax"),
)


def _floor(module: str) -> int:
    best, floor = -1, None
    for i, prefixes in enumerate(FLOORS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, floor = len(p), i
    assert floor is not None, f"{module} is on no floor: add it to FLOORS"
    return floor


def test_no_import_runs_up_the_floors():
    up = []
    for p in ROOT.rglob("*.py"):
        name = _module_name(p)
        for dep in sorted(_imports(p, name)):
            if dep != "vacjax" and _floor(dep) > _floor(name):
                up.append(f"{name} → {dep}")
    assert not up, "imports up the floors: " + ", ".join(up)
