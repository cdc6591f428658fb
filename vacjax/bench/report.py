"""docs/performance.md's tables from ``vacjax bench --json`` files: one markdown table per file,
headed by the machine, versions and date the file records, and the command that made it.

    vacjax --no-cache bench --model gen3_planar3 --batch 1,64,1024,4096 --steps 1000 --json planar.json
    vacjax --no-cache bench --model gen3 --batch 64,1024 --steps 200 --json gen3.json
    python -m vacjax.bench.report planar.json gen3.json     # markdown on stdout
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

from vacjax.bench.command import TABLE_COLUMNS, _fmt


def _machine(doc: dict) -> str:
    v = doc.get("versions", {})
    device = doc.get("device", "?")
    cpu = doc.get("cpu") or ""
    cores = doc.get("cpu_count")
    where = f"{device}" + (f", {cpu}" if cpu else "") + (f", {cores} cores" if cores else "")
    return (f"{where}; jax {v.get('jax', '?')}, jaxlib {v.get('jaxlib', '?')}, mujoco "
            f"{v.get('mujoco', '?')}; {doc.get('date', '?')}")


def table(doc: dict) -> str:
    """One bench document as a markdown section: machine line, command, table of its rows."""
    rows = doc.get("results") or []
    columns = [(k, h) for k, h in TABLE_COLUMNS if any(r.get(k) is not None for r in rows)]
    batches = ",".join(str(r["batch"]) for r in rows)
    lines = [f"**{doc.get('model', '?')}**, {doc.get('steps', '?')} steps — {_machine(doc)}", "",
             f"    vacjax bench --model {doc.get('model')} --batch {batches} "
             f"--steps {doc.get('steps')}", "",
             "| " + " | ".join(h for _, h in columns) + " |",
             "|" + "|".join("---:" for _ in columns) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k, _ in columns) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m vacjax.bench.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", help="vacjax bench --json outputs")
    args = p.parse_args(argv)
    parts = []
    for name in args.files:
        try:
            doc = json.loads(pathlib.Path(name).read_text())
        except (OSError, ValueError) as e:
            print(f"vacjax bench report: {name!r}: not a readable bench JSON ({e})",
                  file=sys.stderr)
            return 2
        if not isinstance(doc, dict) or not doc.get("results"):
            print(f"vacjax bench report: {name!r}: no 'results' (expected a vacjax bench --json "
                  "file of a throughput run)", file=sys.stderr)
            return 2
        parts.append(table(doc))
    print("\n\n".join(parts))
    return 0


if __name__ == "__main__":
    sys.exit(main())
