"""The command line's error boundary: what the user sees when a command fails, and its exit code.

======  ======================================================================================================
exit    when
======  ======================================================================================================
0       success
1       ``bench``: some runs failed or timed out (the summary is written and printed); any command: an internal
        error (a defect: one line naming it; ``--debug`` shows the traceback)
2       a user error, one line ``error: ...`` and no traceback: a bad scene, recording, checkpoint, argument or
        output path (``interact.core.errors.UserError``), an OS error on a named path (a missing or read-only
        folder)
3       ``plan --strict``: the plan is the planner's fallback (a controlled stop), not a plan of its own
130     interrupted (Ctrl-C); ``bench`` says how to resume
======  ======================================================================================================

Kept free of heavy imports (numpy, torch, the planners): every command, ``--help`` included, goes through it.
"""

from __future__ import annotations

import math
import os
import shlex
import sys
import traceback
from collections.abc import Callable, Sequence

from interact.core.errors import UsageError, UserError

EXIT_OK, EXIT_FAILED_RUNS, EXIT_USER_ERROR, EXIT_FALLBACK, EXIT_INTERRUPTED = 0, 1, 2, 3, 130
EXIT_INTERNAL = 1
DEBUG_FLAG = "--debug"


def take_debug(argv: Sequence[str]) -> tuple[list[str], bool]:
    """``argv`` without ``--debug`` (accepted before or after the command) and whether it was there."""
    rest = [a for a in argv if a != DEBUG_FLAG]
    return rest, len(rest) != len(argv)


def _print_error(message: str) -> None:
    """One line on stderr, printable whatever the terminal's encoding (a lone surrogate in a file's text
    otherwise raised UnicodeEncodeError while reporting the error)."""
    line = " ".join(str(message).split())
    encoding = getattr(sys.stderr, "encoding", None) or "utf-8"
    line = line.encode(encoding, "backslashreplace").decode(encoding, "replace")
    print(f"error: {line}", file=sys.stderr)


# Checks of numeric options, by the attribute argparse gives them: (predicate, requirement). An option absent from
# a command, or left at None (its default: "all", "auto"), is not checked.
_ARGUMENT_RULES: dict[str, tuple[Callable[[float], bool], str]] = {
    "repeat": (lambda v: v >= 1, "must be >= 1"),
    "stride": (lambda v: v >= 1, "must be >= 1"),
    "agents": (lambda v: v >= 1, "must be >= 1"),
    "vehicles": (lambda v: v >= 1, "must be >= 1"),
    "steps": (lambda v: v >= 1, "must be >= 1"),
    "scenarios": (lambda v: v >= 1, "must be >= 1"),
    "samples": (lambda v: v >= 1, "must be >= 1"),
    "max_logs": (lambda v: v >= 1, "must be >= 1"),
    "epochs": (lambda v: v >= 1, "must be >= 1"),
    "batch_size": (lambda v: v >= 1, "must be >= 1"),
    "threads": (lambda v: v >= 1, "must be >= 1"),
    "start": (lambda v: v >= 0, "must be >= 0"),
    "minutes": (lambda v: math.isfinite(v) and v > 0, "must be a finite number of minutes > 0"),
}


def check_arguments(args) -> None:
    """Raise ``UsageError`` for the first numeric option outside its range (``_ARGUMENT_RULES``): e.g.
    ``render --stride 0``. ``bench``'s ``--timeout``, ``--limit`` and ``--workers`` are checked by
    ``run_benchmark`` itself (its ``ValueError`` is the same one line, exit 2)."""
    for name, (ok, requirement) in _ARGUMENT_RULES.items():
        value = getattr(args, name, None)
        if isinstance(value, (int, float)) and not isinstance(value, bool) and not ok(value):
            raise UsageError(f"--{name.replace('_', '-')}", value, requirement)


def resume_hint(argv: Sequence[str]) -> str:
    """The ``interact bench`` command line that continues an interrupted one: ``--resume`` added, ``--overwrite``
    dropped (it would delete what the interrupted run saved)."""
    rest = [a for a in argv if a != "--overwrite"]
    if "--resume" not in rest:
        rest.append("--resume")
    return "interact " + shlex.join(rest)


def guarded(run: Callable[[], int], argv: Sequence[str], debug: bool = False) -> int:
    """``run()``'s exit code, with every exception turned into one line and an exit code (module docstring)."""
    try:
        return run()
    except KeyboardInterrupt:
        command = next((a for a in argv if not a.startswith("-")), "")
        if command == "bench":
            print(f"\ninterrupted: the finished runs are saved; continue with:\n  {resume_hint(argv)}", file=sys.stderr)
        else:
            print("\ninterrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # the reader of our stdout went away (``interact scenarios list | head``): not an error
        # Python would report the pipe again when it flushes stdout at exit; point stdout at /dev/null instead.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except UserError as exc:
        if debug:
            traceback.print_exc()
        _print_error(str(exc))
        return EXIT_USER_ERROR
    except OSError as exc:  # a path the user named: a missing folder for --png, a read-only --out, ...
        if debug:
            traceback.print_exc()
        where = f"{exc.filename}: " if exc.filename else ""
        _print_error(f"{where}{exc.strerror or exc}")
        return EXIT_USER_ERROR
    except Exception as exc:  # noqa: BLE001 - a defect, still one line unless --debug
        if debug:
            traceback.print_exc()
            return EXIT_INTERNAL
        _print_error(f"internal error ({type(exc).__name__}: {exc}); run again with {DEBUG_FLAG} for the traceback, "
                     "and please report it")
        return EXIT_INTERNAL


def plan_exit_code(fell_back: bool, error: str | None, strict: bool) -> int:
    """``interact plan``: a fallback plan is reported by a warning line on stderr; under ``--strict`` it is also
    exit code 3."""
    if not fell_back:
        return EXIT_OK
    print(f"warning: the planner fell back to its controlled stop ({error}); this is no plan of its own"
          + ("" if strict else " (--strict makes it exit 3)"), file=sys.stderr)
    return EXIT_FALLBACK if strict else EXIT_OK


def bench_exit_code(summary: dict) -> int:
    """``interact bench``: 1 when any run failed or timed out (its row scores 0 and the summary lists it), else 0."""
    failed = summary.get("failures") or []
    if failed:
        print(f"{len(failed)} run(s) failed: exit code {EXIT_FAILED_RUNS}", file=sys.stderr)
        return EXIT_FAILED_RUNS
    return EXIT_OK
