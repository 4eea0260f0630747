"""The ``bridge`` command.

Each area of the package owns its sub-commands in ``bridge/<area>/cli.py`` through a
``register(subparsers)`` function; handlers import their heavy dependencies lazily so that
``bridge --help`` stays fast.  A handler returns an exit code; ``BridgeError`` becomes a one-line
message and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from bridge import __version__
from bridge.errors import BridgeError

AREAS = ("bridge.data.cli", "bridge.sim.cli", "bridge.training.cli", "bridge.runtime.cli", "bridge.eval.cli")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bridge",
        description="BRIDGE: gated mixture of diffusion-policy experts for contact-rich manipulation.",
    )
    parser.add_argument("--version", action="version", version=f"bridge-policy {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in AREAS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as e:  # an area not installed in this build
            if e.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except BridgeError as e:
        print(f"bridge: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("bridge: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
