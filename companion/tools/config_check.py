"""`companion config check FILE`: validate a config and print it with every default filled in."""
from __future__ import annotations

import argparse
import sys

from companion.config import ConfigError, dump_config, load_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    check = sub.add_parser("check", help="validate FILE and print the defaulted config")
    check.add_argument("file")


def run(args: argparse.Namespace) -> int:
    try:
        config = load_config(args.file)
    except ConfigError as exc:
        print(exc, file=sys.stderr)
        return 2
    sys.stdout.write(dump_config(config))
    return 0
