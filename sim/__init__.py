"""csisynth: a symbolic-to-numeric model compiler for flexible multi-payload spacecraft.

The Python API (`csisynth.api`), re-exported here::

    import csisynth as cs

    plant = cs.generate()                               # compile the embedded UARS (once)
    run = cs.simulate(plant, "mls-scan", duration=20)   # a Trajectory, SI units

The names load on first use (PEP 562), so ``import csisynth`` and ``csi --help`` stay fast.
"""

from __future__ import annotations

import importlib
import os

# OpenBLAS's idle threads spin 2^28 cycles (some 0.1 s) after each threaded call before they sleep; csisynth
# calls small dense LAPACK and BLAS between compiled loops, and the spinning took the core the next call
# needed (measured on csi simulate mls-scan: 0.1-0.2 s of CPU on a loaded 2-core machine; through the Python
# API with etd's error control, which makes step matrices between its loop's calls, 1.1-1.2 against 2.2-3.4 s
# on an idle one; results bit-identical: the same threads split the same work). 2^20 cycles (under 1 ms) instead,
# here so that the API has it as the csi command does: read when numpy or scipy first loads OpenBLAS (no
# effect where the caller imported numpy before csisynth). A value in the environment wins.
os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "20")

__version__ = "0.1.0"  # the one place of the version: pyproject.toml's is read from here (dynamic)

__all__ = [
    "FrequencyResponse",
    "RunFailure",
    "UsageError",
    "UserError",
    "description_path",
    "export_fmu",
    "frequency_response",
    "generate",
    "interaction_table",
    "jitter",
    "linearize",
    "load",
    "margins",
    "montecarlo",
    "operating_point",
    "read_result",
    "scenario",
    "scenarios",
    "sensitivity",
    "simulate",
    "tune",
    "tune_frequency",
]

_ERRORS = ("RunFailure", "UsageError", "UserError")


def __getattr__(name: str):
    if name not in __all__:
        raise AttributeError(f"module 'csisynth' has no attribute {name!r}")
    module = importlib.import_module("csisynth.modelgen.contract.errors" if name in _ERRORS else "csisynth.api")
    value = getattr(module, name)
    globals()[name] = value  # once loaded, an ordinary attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
