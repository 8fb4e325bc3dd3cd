"""The error style every CLI shares (pmjax, pmtorch, parity, pmcore).

An error is one line on stderr, `<prog> <command>: error: <what>`, naming the file, key or value
and what to do, with exit status 2 and no traceback. `--debug` anywhere on the command line (or
`PM_DEBUG=1`) lets the exception propagate with its traceback instead.

Expected errors are `UserError` (every project error class derives from it: ConfigError,
ContractError, LLMWeightsError, CheckpointError, DataError, SourceError, ...), `OSError` (a
missing, unreadable or unwritable path) and `ValueError`; any other exception is reported in the
same one-line form as an internal error with exit status 1.
"""

from __future__ import annotations

import argparse
import math
import os
import sys

__all__ = ["UserError", "DataError", "NonFiniteError", "RunDirError", "DEBUG_ENV",
           "cli_main", "describe", "positive_int", "add_debug_flag", "first_nonfinite",
           "check_finite_arrays", "finite_number", "check_finite_step"]

DEBUG_ENV = "PM_DEBUG"
_MAX_CHARS = 1200


class UserError(Exception):
    """An input (file, key, value, folder) the user can fix; the message names it."""


class DataError(UserError, ValueError):
    """No usable scenes where the flags point."""


class NonFiniteError(UserError, ArithmeticError):
    """A NaN or infinity in weights, a loss or metrics."""


class RunDirError(UserError):
    """An output folder that belongs to another run (lock) or holds one already."""


def _one_line(text: str) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= _MAX_CHARS else text[:_MAX_CHARS] + " ..."


def describe(e: BaseException) -> str:
    """The one-line text of an exception (an OSError as `path: reason`)."""
    if isinstance(e, OSError) and e.filename is not None and e.strerror:
        names = f"{e.filename}" + (f" -> {e.filename2}" if e.filename2 else "")
        hint = ""
        if isinstance(e, PermissionError):
            hint = " (choose a folder you can write, e.g. another --out, or fix its permissions)"
        elif isinstance(e, IsADirectoryError):
            hint = " (a file is expected here)"
        return _one_line(f"{names}: {e.strerror}{hint}")
    text = str(e) or type(e).__name__
    if isinstance(e, KeyError) and not isinstance(e, UserError):
        text = f"missing key {text}"
    return _one_line(text)


def _expected(e: BaseException) -> bool:
    return isinstance(e, (UserError, OSError, ValueError))


def _debug(argv: list[str]) -> tuple[bool, list[str]]:
    """(whether --debug or PM_DEBUG=1 asks for tracebacks, argv without --debug)."""
    cut = argv.index("--") if "--" in argv else len(argv)
    head = [a for a in argv[:cut] if a != "--debug"]
    return (len(head) != cut or os.environ.get(DEBUG_ENV) == "1"), head + argv[cut:]


def _command(prog: str, argv: list[str]) -> str:
    sub = next((a for a in argv if not a.startswith("-")), None)
    return f"{prog} {sub}" if sub else prog


def cli_main(prog: str, body, argv: list[str] | None = None) -> int:
    """Runs `body(argv) -> int` (a CLI's work) in the shared error style; returns the status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug, argv = _debug(argv)
    try:
        return body(argv)
    except KeyboardInterrupt:
        if debug:
            raise
        print(f"{_command(prog, argv)}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # noqa: BLE001 - every error becomes one line (or a traceback)
        if debug:
            raise
        if _expected(e):
            print(f"{_command(prog, argv)}: error: {describe(e)}", file=sys.stderr)
            return 2
        print(f"{_command(prog, argv)}: internal error: {type(e).__name__}: {describe(e)} "
              f"(rerun with --debug or {DEBUG_ENV}=1 for the traceback)", file=sys.stderr)
        return 1


def add_debug_flag(parser: argparse.ArgumentParser) -> None:
    """Lists --debug in a parser's help (cli_main takes it out of argv before parsing)."""
    parser.add_argument("--debug", action="store_true",
                        help=f"show an error's traceback (anywhere on the command line; also "
                             f"{DEBUG_ENV}=1)")


def positive_int(text: str) -> int:
    """argparse type: an int >= 1."""
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {n}")
    return n


def first_nonfinite(named) -> tuple[str, str] | None:
    """(name, what) of the first array in `named` ((name, array) pairs) holding NaN or inf."""
    import numpy as np

    for name, a in named:
        a = np.asarray(a)
        if a.dtype.kind not in "fc" and "float" in str(a.dtype):  # bfloat16 (ml_dtypes)
            a = a.astype(np.float32)
        if a.dtype.kind not in "fc" or a.size == 0:
            continue
        ok = np.isfinite(a)
        if not ok.all():
            n_nan = int(np.isnan(a).sum())
            n_inf = int(a.size - ok.sum() - n_nan)
            return name, f"{n_nan} NaN and {n_inf} infinite of {a.size} values"
    return None


def check_finite_arrays(named, where: str, error=NonFiniteError) -> None:
    """Raises `error` naming `where` and the first tensor with a NaN or infinity."""
    bad = first_nonfinite(named)
    if bad is not None:
        raise error(f"{where}: tensor {bad[0]} is not finite ({bad[1]}); refusing to load it")


def finite_number(x) -> bool:
    try:
        return math.isfinite(float(x))
    except (TypeError, ValueError):
        return False


def check_finite_step(step: int, values: dict, batch: dict) -> None:
    """Raises NonFiniteError naming the step and the batch's scenario ids when a train step's
    `loss` or `grad_norm` (host floats in `values`) is NaN or infinite."""
    import math

    bad = {k: values[k] for k in ("loss", "grad_norm") if k in values and not math.isfinite(values[k])}
    if bad:
        ids = [str(x) for x in batch.get("scenario_id", [])]
        raise NonFiniteError(
            f"train step {step}: non-finite {', '.join(f'{k} {v}' for k, v in bad.items())} on "
            f"the batch of scenarios {ids}; training stops here and no checkpoint holds this "
            "step (lower train.lr, or check these scenes and llm.weights)")
