"""The ``facetrack`` console command.

Each subsystem contributes its subcommands through a ``register(subparsers)`` function in
its own ``cli`` module, listed in ``_COMMAND_MODULES``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

_COMMAND_MODULES = (
    "service.core.cli",  # model build, track, eval
    "service.fap.cli",  # fba decode / convert / render
    "service.web.cli",  # serve
)


#: Top-level modules of the ``server`` extra (a client-only install lacks them).
_SERVER_MODULES = frozenset(
    {"scipy", "numba", "fastapi", "starlette", "uvicorn", "prometheus_client", "multipart",
     "matplotlib", "fastapi_offline", "redis"}
)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser with every subsystem's subcommands."""
    parser = argparse.ArgumentParser(prog="facetrack", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # subsystem not written yet
            if exc.name == name:
                continue
            raise
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the process exit status."""
    try:
        # the subcommands' modules import the service's libraries (numba, scipy, FastAPI):
        # a client-only install fails here already, and gets the same message
        parser = build_parser()
        args = parser.parse_args(argv)
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.split(".")[0] in _SERVER_MODULES:
            print(
                f"facetrack: error: {exc.name} is missing: this is a client-only install; "
                "the service needs pip install 'facetrack[server]'",
                file=sys.stderr,
            )
            return 2
        raise
    except BrokenPipeError:  # `facetrack fba decode x.fba | head`: the reader had enough
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second error when Python flushes at exit
        return 0
    except (ValueError, OSError) as exc:
        print(f"facetrack: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
