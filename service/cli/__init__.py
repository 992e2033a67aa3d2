"""The ``dfvo`` command: one module per command family (run and eval, the service and its clients,
models, benchmarks); this one assembles the parser and turns expected errors into one-line messages."""

from __future__ import annotations

import argparse
import sys

from dfvo_core import DfvoError
from models.registry import UnknownModelSetError
from service.cli import bench, models, run, serve

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="dfvo", description="DF-VO monocular visual odometry")
    sub = p.add_subparsers(dest="command", required=True)
    for family in (run, bench, models, serve):
        family.add_commands(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except UnknownModelSetError as exc:
        print(f"dfvo: error: {exc}", file=sys.stderr)
        return 2
    except DfvoError as exc:
        print(f"dfvo: error: {exc}", file=sys.stderr)
        return 2
