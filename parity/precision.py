"""The precisions `parity check` runs in, in a module without NumPy: the CLI builds its parser
from it without importing the check (`parity --help` answers at once)."""

__all__ = ["PRECISIONS", "DEFAULT_PRECISION"]

PRECISIONS = ("float64", "float32")
DEFAULT_PRECISION = "float64"
