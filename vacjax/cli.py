"""The ``vacjax`` command line. Each command lives in its own module with ``register(sub)``."""

from __future__ import annotations

import argparse
import importlib
import sys

# Each command module adds its subcommand with ``register(sub)``.
COMMAND_MODULES = (
    "vacjax.simulate",
    "vacjax.studies.sweep",
    "vacjax.studies.heatmap",
    "vacjax.studies.paper",
    "vacjax.studies.sensitivity",
    "vacjax.studies.tune",
    "vacjax.studies.certify",
    "vacjax.bench",
    "vacjax.docs",
    "vacjax.studies.compare",
    "vacjax.export_ros2",
    "vacjax.arm",
)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter, argparse.RawDescriptionHelpFormatter):
    """``--help`` shows each option's default and keeps descriptions' line breaks. Empty
    defaults (an unset flag, a repeatable option with none given) and help texts that already
    say their default are left as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "default" in text or action.default in (None, False, [], ()):
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="vacjax",
        description="Batched JAX/MuJoCo-MJX simulator for sliding-mode variable admittance control.",
    )
    parser.add_argument("--no-cache", action="store_true",
                        help="do not use JAX's persistent compilation cache")
    parser.add_argument("--cache-dir", default=None, help="compilation cache directory")
    parser.add_argument("--cpu-devices", type=int, default=1, metavar="N",
                        help="XLA:CPU devices to shard the batch of a sweep, the paper's "
                             "metrics runs or the benchmark over "
                             "(0: one per core; ~2x the throughput of one device on 2 cores; "
                             "a planar sweep keeps one device's bits, other runs agree to "
                             "float32 rounding; a count in XLA_FLAGS or JAX_NUM_CPU_DEVICES "
                             "wins) "
                             "(default: 1)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    import vacjax  # noqa: F401  (its XLA flags, before any backend starts)
    from vacjax import compile_progress, provenance, xla_flags
    from vacjax.setup.config import ConfigError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if args.cpu_devices < 0:
        print(f"vacjax: configuration error: --cpu-devices {args.cpu_devices!r}: expected 0 "
              "(one per core) or a positive count", file=sys.stderr)
        return 2
    if args.cpu_devices != 1:
        xla_flags.apply_cpu_devices(args.cpu_devices or None)
    if args.cache_dir is not None:  # a path that cannot be a cache is refused even unused
        from vacjax import outputs

        try:
            outputs.check_dir(args.cache_dir, "--cache-dir")
        except ConfigError as e:
            print(f"vacjax: configuration error: {e}", file=sys.stderr)
            return 2
    if not args.no_cache:
        provenance.enable_compilation_cache(args.cache_dir)
    compile_progress.collect_less()
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"vacjax {args.command}: configuration error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head & co.: not an error of ours
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"vacjax {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
