"""The precisions `parity check` runs in and its XLA compile options, in a module without NumPy:
the CLI builds its parser from it without importing the check (`parity --help` answers at once),
and tests/conftest.py reads the flags before JAX is imported."""

__all__ = ["PRECISIONS", "DEFAULT_PRECISION", "FAST_COMPILE_FLAGS"]

PRECISIONS = ("float64", "float32")
DEFAULT_PRECISION = "float64"

# XLA:CPU options that cut the compile time of the check's graphs by about half (a check is
# mostly compiling the three-frame forward and forward + backward): no fusion emitters, no LLVM
# optimisation. `parity check --fast-compile` sets XLA_FLAGS to them when XLA_FLAGS is unset;
# the check's rows show any effect on the numerics.
FAST_COMPILE_FLAGS = ("--xla_cpu_use_fusion_emitters=false --xla_backend_optimization_level=0 "
                      "--xla_llvm_disable_expensive_passes=true")
