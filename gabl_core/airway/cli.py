"""`gabl airway …`: airway subcommands (each a subparser with `func(args) -> int`).

`generate` comes from procedural.py (`add_generate_parser`); the airway load/check commands are
added here by their module the same way.
"""
from __future__ import annotations

import argparse


def main(argv: list[str], prog: str = "gabl airway") -> int:
    from .procedural import add_generate_parser

    ap = argparse.ArgumentParser(prog=prog, description="load, check and generate airways")
    sub = ap.add_subparsers(dest="command", required=True)
    add_generate_parser(sub)
    args = ap.parse_args(argv)
    return int(args.func(args) or 0)
