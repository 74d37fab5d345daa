"""The error boundary every command line entry point runs inside, and the exit codes they share.

A mistake the user can fix (a bad config key or value, a missing or damaged file) prints one
`error:` paragraph that names the file / key / value and what to do, and exits with
`EXIT_USER_ERROR` (2); a bug prints its traceback as usual (exit 1). `--debug` anywhere on the
command line (it is removed before the program parses its flags) or `ECOT_DEBUG=1` shows the
traceback of user errors too. Exit codes:

    0   done
    1   a bug, or a run stopped by a fault it reports (e.g. a NaN loss)
    2   user error: fix the named input and rerun                       (EXIT_USER_ERROR)
    75  pre-empted (SIGTERM): the state is saved, rerun to resume       (EXIT_PREEMPTED, EX_TEMPFAIL)
    130 interrupted (Ctrl-C)

A user error is a `UserError`, or a ValueError / FileNotFoundError / FileExistsError /
NotADirectoryError / KeyError raised by this project's own checks (the innermost frame of the
traceback is in ecot_jax, train.py, eval.py or configs/); the same types raised from inside a
library are not classified, since their messages rarely say what to do. Use:

    if __name__ == "__main__":
        sys.exit(cli.run(main, prog="python -m ecot_jax.hf"))      # main(argv) -> int | None

>>> def main(argv):
...     raise UserError("config.data.max_tokens=8 is too small; set it to 256")
>>> run(main, prog="demo", argv=["demo"])  # the paragraph goes to stderr
2
"""

from __future__ import annotations

import os
import sys
import textwrap
import traceback
from typing import Callable, Sequence

EXIT_FAILURE = 1
EXIT_USER_ERROR = 2
EXIT_PREEMPTED = 75  # EX_TEMPFAIL of sysexits.h: "try again later"
EXIT_INTERRUPTED = 130
DEBUG_FLAG = "--debug"
DEBUG_ENV = "ECOT_DEBUG"

_REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_OWN_PATHS = (os.path.join(_REPO, "ecot_jax") + os.sep, os.path.join(_REPO, "configs") + os.sep,
              os.path.join(_REPO, "train.py"), os.path.join(_REPO, "eval.py"))
_CLASSIFIED = (ValueError, FileNotFoundError, FileExistsError, NotADirectoryError, KeyError)


class UserError(Exception):
    """A mistake in the user's input; the message names it and says what to do."""

    exit_code = EXIT_USER_ERROR


class Preempted(Exception):
    """Raised by a program that saved its state on SIGTERM and must exit EXIT_PREEMPTED."""

    exit_code = EXIT_PREEMPTED


def debug_requested(argv: Sequence[str] | None = None) -> bool:
    argv = sys.argv if argv is None else argv
    return DEBUG_FLAG in argv or os.environ.get(DEBUG_ENV, "").lower() in ("1", "true", "yes")


def _raised_by_us(error: BaseException) -> bool:
    tb = error.__traceback__
    if tb is None:
        return False
    while tb.tb_next is not None:
        tb = tb.tb_next
    filename = os.path.abspath(tb.tb_frame.f_code.co_filename)
    return filename.startswith(_OWN_PATHS) or filename in _OWN_PATHS


def is_user_error(error: BaseException) -> bool:
    """Whether `error` is printed as one `error:` paragraph (see the module docstring)."""
    if isinstance(error, (UserError, Preempted)) or hasattr(type(error), "exit_code"):
        return True
    return isinstance(error, _CLASSIFIED) and _raised_by_us(error)


def message_of(error: BaseException) -> str:
    # KeyError repr()s its message; the others print as given.
    text = str(error.args[0]) if isinstance(error, KeyError) and error.args else str(error)
    return text.strip() or type(error).__name__


def report(error: BaseException, prog: str, stream=None) -> int:
    """Prints the `error:` paragraph of a user error; returns its exit code."""
    stream = sys.stderr if stream is None else stream
    code = int(getattr(type(error), "exit_code", EXIT_USER_ERROR))
    label = "error" if code != EXIT_PREEMPTED else "pre-empted"
    body = message_of(error)
    lines = body.splitlines() or [body]
    print(f"{prog}: {label}: {lines[0]}", file=stream)
    for line in lines[1:]:
        print(textwrap.indent(line, "  ") if not line.startswith(" ") else line, file=stream)
    if code == EXIT_USER_ERROR:
        print(f"(rerun with {DEBUG_FLAG} or {DEBUG_ENV}=1 for the traceback)", file=stream)
    stream.flush()
    return code


def run(main: Callable[[list[str]], int | None], *, prog: str, argv: Sequence[str] | None = None) -> int:
    """Runs `main(argv)` (argv without `--debug`) inside the boundary; returns the exit code."""
    argv = list(sys.argv if argv is None else argv)
    debug = debug_requested(argv)
    argv = [arg for arg in argv if arg != DEBUG_FLAG]
    try:
        code = main(argv)
    except SystemExit as exit_:
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else _print_exit_message(code))
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BaseException as error:  # noqa: BLE001 (this is the boundary)
        if not is_user_error(error):
            raise
        if debug:
            traceback.print_exc()
        return report(error, prog)
    return 0 if code is None else int(code)


def _print_exit_message(message) -> int:
    print(message, file=sys.stderr)
    return EXIT_FAILURE


def absl_main(main: Callable[[list[str]], int | None], flags_parser=None) -> Callable[[list[str]], int | None]:
    """`main` of an absl program as a `run` target: `cli.run(cli.absl_main(main), prog=...)`."""
    from absl import app

    def call(argv: list[str]):
        kwargs = {} if flags_parser is None else {"flags_parser": flags_parser}
        return app.run(main, argv=argv, **kwargs)

    return call
