"""The ``calperun`` command line.

Each subcommand is a module of :mod:`calperun_plan.commands` (its name is the command's name)
with ``DESCRIPTION``, ``add_arguments(parser)`` and ``run(args) -> int``; its one-line help is
in :data:`calperun_plan.commands.SUMMARIES`. Only the module of the command being run is
imported, so ``calperun --help`` imports none of the library's heavy modules (solvers,
plotting, the store, the calibration stack). A command module may also define
``before_parsing(argv)``, called with the unparsed command line before its parser is built
(validate / sweep import their ``--plugin`` planners there, so that they are among the
``--planner`` choices); its ``ValueError`` / ``TypeError`` is a usage error.

Every failure ends in one line on standard error, ``calperun <command>: error: <message>``,
and a non-zero exit status, never a traceback: 2 for bad arguments or input (argparse errors,
and ``ValueError`` / ``TypeError`` from the checks and the library), 1 for a failure while
running (``OSError``, anything unexpected), 130 when interrupted. Set ``CALPERUN_TRACEBACK=1``
to see the traceback of an unexpected error.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from calperun_plan import commands
from calperun_plan.commands import SUMMARIES

EPILOG = ("Exit status: 0 on success, 2 for bad arguments or input, 1 for a failure while "
          "running, 130 when interrupted. Every error is one line on standard error.")


def _one_line(message: str) -> str:
    """A message as one line (library messages may hold newlines)."""
    return " ".join(str(message).split())


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (the usage is in ``--help``)."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def command_module(name: str):
    """The module of command ``name`` (imported here, on use: see the module docstring)."""
    return importlib.import_module(f"{commands.__name__}.{name}")


def command_modules() -> dict:
    """Every subcommand module by command name (imports them all)."""
    return {name: command_module(name) for name in SUMMARIES}


def build_parser(only=None) -> argparse.ArgumentParser:
    """The argument parser of ``calperun``.

    Parameters
    ----------
    only : collection of str, optional
        Commands whose modules are imported and arguments added (default: every command's).
        The others are still listed, with their one-line help.
    """
    parser = _Parser(
        prog="calperun", epilog=EPILOG,
        description="Calibrated BEV perception uncertainty and chance-constrained planning.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, summary in SUMMARIES.items():
        p = sub.add_parser(name, help=summary, epilog=EPILOG)
        p.set_defaults(command_parser=p)
        if only is None or name in only:
            module = command_module(name)
            p.description = module.DESCRIPTION
            p.set_defaults(func=module.run)
            module.add_arguments(p)
    return parser


def _command_in(argv: list[str]) -> str | None:
    """The command named on the command line: the first word that is not an option (the
    top-level parser takes no option with a value)."""
    return next((a for a in argv if not a.startswith("-")), None)


def _describe_os_error(exc: OSError) -> str:
    """An OSError as "<problem>: '<path>'" (``str`` alone may lack the path or hold errno)."""
    if exc.strerror is None:
        return str(exc)
    text = exc.strerror
    if exc.filename is not None:
        text += f": {os.fsdecode(exc.filename)!r}"
        if exc.filename2 is not None:
            text += f" -> {os.fsdecode(exc.filename2)!r}"
    return text


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``calperun`` console script.

    Returns the exit status; argument errors raise ``SystemExit(2)`` as argparse does.
    """
    argv = sys.argv[1:] if argv is None else [str(a) for a in argv]
    command = _command_in(argv)
    module = command_module(command) if command in SUMMARIES else None
    hook = getattr(module, "before_parsing", None)
    if hook is not None:
        try:
            hook(argv)
        except (TypeError, ValueError) as exc:
            print(f"calperun {command}: error: {_one_line(exc)}", file=sys.stderr)
            return 2
    parser = build_parser(only=() if command is None else (command,))
    args, extra = parser.parse_known_args(argv)
    if extra:  # reported by the command's parser, so the message names the command
        (getattr(args, "command_parser", None) or parser).error(
            f"unrecognized arguments: {' '.join(extra)}")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    prog = f"calperun {args.command}"

    def fail(message: str, status: int) -> int:
        print(f"{prog}: error: {_one_line(message)}", file=sys.stderr)
        return status

    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return fail("interrupted", 130)
    except (TypeError, ValueError) as exc:  # bad input: a clear message, not a traceback
        return fail(str(exc), 2)
    except BrokenPipeError:  # output piped into a program that stopped reading (head)
        try:  # nothing more can be printed there; keep the interpreter's exit quiet too
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return 1
    except OSError as exc:
        return fail(_describe_os_error(exc), 1)
    except Exception as exc:
        if os.environ.get("CALPERUN_TRACEBACK"):
            raise
        return fail(f"unexpected {type(exc).__name__}: {exc} (set CALPERUN_TRACEBACK=1 for the "
                    "traceback)", 1)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
