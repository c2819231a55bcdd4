"""blinr: track cars in camera video by inverse rendering (fit a generative 3D car to every detection, then track).

Start with "blinr demo" (synthetic street, INR and AB3DMOT, metrics and a video); "blinr COMMAND --help"
tells each command's options.

Developers: each sub-command lives in its own module under ``blinr.commands``. A command module defines
``register(subparsers)`` which adds its parser and sets ``func`` (called with the parsed namespace,
returns an exit code). Modules import heavy
libraries (torch, bpy) inside their functions, so ``blinr --help`` stays fast. Bad input raises one of
:func:`input_errors`; :func:`main` turns it into one ``blinr: error:`` line and exit code 2 (``-v``: traceback).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from blinr import __version__

COMMAND_MODULES = [
    "blinr.commands.demo",
    "blinr.commands.prior",
    "blinr.commands.detections",
    "blinr.commands.track",
    "blinr.commands.eval",
    "blinr.commands.explain",
    "blinr.commands.report",
    "blinr.commands.export",
    "blinr.commands.ablate",
    "blinr.commands.synth",
    "blinr.commands.blender",
]


class HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default (unless it says it, or there is none to say)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.default in (None, False, [], argparse.SUPPRESS) or not action.option_strings or "default" in text:
            return text
        return f"{text} (default: %(default)s)"


def _use_formatter(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = HelpFormatter
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _use_formatter(sub)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="blinr", description=__doc__.split("\n\nDevelopers:")[0])
    parser.add_argument("--version", action="version", version=f"blinr {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:  # command not built yet
                continue
            raise
        module.register(sub)
    _use_formatter(parser)
    return parser


def input_errors() -> tuple[type[BaseException], ...]:
    """What bad input, a refused output or a full / read-only disk raises: the user's to fix, not a bug."""
    from blinr.detections.io import DetectionFileError
    from blinr.io import OutputExistsError
    from blinr.run import RunFolderMismatch
    from blinr.track.pipeline import FitterUnavailable

    return (OSError, ValueError, KeyError, DetectionFileError, OutputExistsError, RunFolderMismatch, FitterUnavailable)


def error_line(exc: BaseException) -> str:
    """The user's line for an input error (a KeyError's message without the quotes ``str`` adds)."""
    if isinstance(exc, KeyError) and len(exc.args) == 1 and isinstance(exc.args[0], str):
        return exc.args[0]
    return str(exc)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted; rerun the same command to resume", file=sys.stderr)
        return 130
    except input_errors() as exc:
        if args.verbose:
            raise
        print(f"blinr: error: {error_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
