"""The entry wrapper of the command-line tools: an error the user can fix ends in one line on stderr,

    PROG: error: <the error's first line>

and exit code 2, never a traceback. Every tool's main() is

    def main(argv=None) -> int:
        args = build_parser().parse_args(argv)
        return run_cli(PROG, lambda: _main(args))

where _main returns the exit code (0, or 1 when some work failed) and raises an error of the
runtime.errors family (runtime.Sparse4DError: UsageError, runtime.InputError, DatasetError,
BagError, ...) for what the user can fix. Any other exception is a bug and goes on up with its
traceback. A failure that is not a configuration error but still ends the tool with one line (a
failed verify, the devkit's error) is `return error_exit(PROG, message, 1)`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable

from runtime.apps import first_line, missing_extra
from runtime.errors import Sparse4DError


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """The --help formatter of the tools: "(default: X)" after an option's help only where X says
    something. Left out: a default of None, a flag's (store_true, store_const...), a required or
    positional argument's, and one the help text already states (it says "default")."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if (
            action.default is None
            or action.default is argparse.SUPPRESS
            or action.nargs == 0
            or action.required
            or not action.option_strings
            or "default" in text.lower()
        ):
            return action.help
        return super()._get_help_string(action)


def error_exit(prog: str, message: str, code: int = 2) -> int:
    """Print "PROG: error: MESSAGE" on stderr -> code (the tool's exit code)."""
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def run_cli(
    prog: str,
    body: Callable[[], int],
    *,
    extra: tuple[str, str] | None = None,
    interrupted: str | None = None,
    message: Callable[[BaseException], str] = first_line,
) -> int:
    """body() -> its exit code; a runtime.Sparse4DError -> "PROG: error: message(exc)" (its first line) and 2;
    any other exception goes on up with its traceback (a bug).

    extra: (extra, what) of runtime.apps.EXTRAS: a ModuleNotFoundError of a module that extra brings is
    the line naming the pip command (runtime.apps.missing_extra), e.g. ("export", "exporting"); another
    missing module is handled as any other error. interrupted: the text of "PROG: <text>" for Ctrl-C,
    exit code 130 (None: KeyboardInterrupt goes on up). message: the line of an error (default first_line).
    """
    try:
        return body()
    except KeyboardInterrupt:
        if interrupted is None:
            raise
        print(f"{prog}: {interrupted}", file=sys.stderr)
        return 130
    except Exception as exc:
        line = missing_extra(exc, *extra) if extra is not None and isinstance(exc, ModuleNotFoundError) else None
        if line is None and not isinstance(exc, Sparse4DError):
            raise
        return error_exit(prog, line or message(exc))
