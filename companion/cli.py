"""`companion` command line: a thin dispatcher over one module per subcommand.

Each module named below provides `add_arguments(parser)` and `run(args) -> int`. A bad input
(companion.config.InputError, ConfigError among them) is printed as `companion: error: <message>`
and exits 2; `run` first checks its config as `companion config check` does.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from companion import __version__

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("companion.daemon", "run the navigation daemon (live sensors, --replay DIR or --sim PRESET)"),
    "demo": ("companion.demo", "daemon on a short built-in simulated mission against an emulated autopilot"),
    "sim": ("companion.sim.cli", "generate a simulated coastal mission recording"),
    "replay": ("companion.replay", "run an estimator offline over a recording"),
    "record": ("companion.tools.record", "record live sensors into a recording directory"),
    "inspect": ("companion.tools.inspect", "summarise a recording, pcap or sbgECom file"),
    "import": ("companion.tools.import_recording", "make a recording from an Ouster pcap, an sbgECom log, a reference"),
    "batch": ("companion.batch.cli", "replay + eval over recordings x estimators x parameters (Ray or serial)"),
    "eval": ("companion.tools.eval", "evaluate a TUM trajectory against a reference"),
    "eval-seg": ("companion.vision.eval_seg", "evaluate water/sky/land segmentation on labelled images"),
    "train-seg": ("companion.tools.train_seg", "train the cnn segmenter on the real photographs and simulator frames"),
    "map": ("companion.tools.map", "build or show coastline maps"),
    "config": ("companion.tools.config_check", "validate a config file"),
    "service": ("companion.tools.service", "install the systemd service"),
}


def _command_in(argv: list[str]) -> str | None:
    """The subcommand named on the command line (the first word that is not an option)."""
    return next((word for word in argv if not word.startswith("-")), None)


def build_parser(command: str | None) -> argparse.ArgumentParser:
    """All subcommands are listed; only the one being run is imported (a heavy or broken module
    elsewhere never slows or breaks it)."""
    parser = argparse.ArgumentParser(
        prog="companion", description="GPS-free coastline navigation companion for surface vessels"
    )
    parser.add_argument("--version", action="version", version=f"coastal-companion {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in COMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == command:
            module = importlib.import_module(module_name)
            module.add_arguments(sub_parser)
            sub_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = build_parser(_command_in(argv)).parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    from companion.config import InputError

    try:
        if args.command == "run":
            from companion.tools.config_check import check_run

            check_run(args)
        return int(args._run(args) or 0)
    except InputError as exc:
        print(f"companion: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
