"""The ``propsense`` command line: one subcommand per module in this package.

Each subcommand module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and
``run(args) -> int``. User errors (:class:`~propsense.errors.PropsenseError`) are printed as
one line on stderr with a non-zero exit, never as a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Order is the order ``propsense --help`` lists them in.
SUBCOMMANDS = ["demo", "simulate", "info", "frontend", "run", "eval"]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="propsense",
        description=(
            "Relative state of a quadrotor from an event camera watching its propellers: "
            "per-propeller RPM, body z-axis, position, velocity, roll and pitch."
        ),
    )
    from propsense import __version__

    parser.add_argument("--version", action="version", version=f"propsense {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        try:
            mod = importlib.import_module(f"propsense.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"propsense.cli.{name}":
                continue  # subcommand not built yet
            raise
        p = sub.add_parser(
            mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    from propsense.errors import PropsenseError

    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except PropsenseError as exc:
        print(f"propsense {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"propsense {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 141


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
