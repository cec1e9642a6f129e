"""The `edgs` command. Each stage registers its own sub-commands; this file only dispatches.

Sub-command modules expose `add_parser(subparsers)`, which adds one or more parsers and
sets `func` to a callable taking the parsed args and returning an exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from edgs import _env  # noqa: F401

# (module, what it provides); imported lazily so that `edgs --help` stays fast.
COMMAND_MODULES = [
    "edgs.scene.commands",   # scene info / scene make
    "edgs.init.commands",    # init
    "edgs.train.commands",   # train, eval, demo
    "edgs.app.commands",     # sfm, run, view, render
    "edgs.bench.commands",   # bench
]


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Every option's help ends with its default: "(default: X)" is added unless the help already says
    what the default is (options whose default None means "decided later" state it themselves)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        unset = action.default is None or action.default is False or action.default == argparse.SUPPRESS
        if "default" in text.lower() or unset or action.nargs == 0:
            return text
        return f"{text} (default: %(default)s)"


class _SubCommands(argparse._SubParsersAction):
    """Sub-command parsers whose own --help opens with the one-line help the command list shows."""

    def add_parser(self, name, **kwargs):
        kwargs.setdefault("description", kwargs.get("help"))
        return super().add_parser(name, **kwargs)


class ArgumentParser(argparse.ArgumentParser):
    """argparse's parser with HelpFormatter for itself and every sub-command parser it creates."""

    def __init__(self, *args, **kwargs):
        kwargs["formatter_class"] = HelpFormatter
        super().__init__(*args, **kwargs)
        self.register("action", "parsers", _SubCommands)


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="edgs", description="EDGS: dense-initialised 3D Gaussian Splatting.")
    parser.add_argument("--version", action="store_true", help="print the version and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from edgs.errors import EdgsError

    parser = build_parser()
    args = parser.parse_args(argv)
    if args.version:
        from edgs import __version__

        print(__version__)
        return 0
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (EdgsError, FileNotFoundError) as exc:
        print(f"edgs {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"edgs {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
