"""Toolchain facts shared by the compiler and the runtime: C compile flags and fused multiply-add.

The compiler builds with these flags and records them in the manifest; the runtime checks
from them, without the compiler, that a library runs on this processor.
"""

from __future__ import annotations

import os
from functools import cache

__all__ = [
    "CFLAGS",
    "COLD_CFLAGS",
    "COLD_FUNCTIONS",
    "FMA_FLAG",
    "HOT_CFLAGS",
    "HOT_FUNCTIONS",
    "TICK_LOOP_CFLAGS",
    "fma_flags",
    "runs_here",
]

FMA_FLAG = "-mfma"


@cache
def fma_flags() -> tuple[str, ...]:
    """The fused multiply-add flag for this processor, read once per process.

    Returns
    -------
    tuple of str
        ``("-mfma",)`` on an x86-64 processor that has fused multiply-add (Linux
        ``/proc/cpuinfo``), else empty. With it the generated sums of products take one
        instruction per term where gcc contracts them, which it does at -O1 with
        ``-fexpensive-optimizations`` and above, never at -Og (:data:`HOT_CFLAGS`: the plant's
        outputs and ode; measured 20 % off the UARS outputs at -O2; results differ from a build
        without it in the last bits). Part of the model hash, so ``generate``
        rebuilds on a processor without it, and in the manifest, so that a Plant refuses
        to load such a library there (other architectures fuse by default or lack the flag).
    """
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line.split(":", 1)[1].split() for line in f if line.startswith("flags")), [])
    except OSError:
        return ()
    return (FMA_FLAG,) if os.uname().machine == "x86_64" and "fma" in flags else ()


def runs_here(cflags) -> bool:
    """Whether a library compiled with ``cflags`` runs on this processor (FMA, if it was built with it)."""
    return FMA_FLAG not in cflags or FMA_FLAG in fma_flags()


# -Og for the generated code (the plant's outputs and ode apart: HOT_CFLAGS below): on this
# straight-line code of tens of thousands of operations
# gcc's -O1 spends most of its time in register allocation (and in if-conversion on CasADi's
# conditionals), which -Og keeps cheap at a small cost at run time. Measured with gcc 12 on the
# UARS plant's outputs: 1.9 s of CPU to compile against 7.4 s at -O1 without if-conversion and
# 9.2 s at -O2 without partial-redundancy elimination and the second scheduling pass (the flags
# before), 9.3 against 9.0 us per call; its forward derivative 5.0 against 7.6 s, 25 against
# 22 us. -O0 for the mass matrix, evaluated once per run start and per linearisation (13 against
# 4.5 us per call at -Og; 1.0 against 1.4 s to compile).
CFLAGS = ("-Og", "-fPIC", *fma_flags())
COLD_CFLAGS = ("-O0", "-fPIC", *fma_flags())
COLD_FUNCTIONS = ("mass_matrix", "plant_mass")
# -O1 with -fexpensive-optimizations for the plant's outputs and ode, the right-hand side the etd tick
# loop evaluates at every step (61 % of its time at -Og): gcc contracts the products and sums into
# fused multiply-adds only with expensive optimisations at -O1 and above (none at -Og, with the flag or
# without), which takes the UARS plant's body from 51.4 k to 39.6 k instructions (7.7 k vfmadd, 3.4 k
# vfnmadd). Measured with gcc 12 on a loaded 2-core machine, alternated: 5.4 against 1.6-2.2 s of CPU to
# compile; the 700 s of mls-scan (bench row A3) 0.266-0.326 s of CPU (median 0.276) against 0.287-0.395
# (median 0.309). Plain -O1 gives no FMA and no gain (7.4-8.2 against 7.6-8.3 us per call). The price is
# in `generate` from clean, where the plant's unit becomes the last to finish: 22.6 and 25.0 against
# 19.6 and 20.0 s of wall under a load of 3 (HOT_FUNCTIONS empty takes the -Og build back).
# -fno-semantic-interposition lets gcc inline CasADi's exported helpers (casadi_sq, fmin, fmax, fabs:
# 266 calls a evaluation on UARS, 2.6 % of the body's samples in a profile) as the library binds
# them to itself anyway (-Bsymbolic at the link).
HOT_CFLAGS = ("-O1", "-fexpensive-optimizations", "-fno-semantic-interposition", "-fPIC", *fma_flags())
HOT_FUNCTIONS = ("plant_outputs", "plant_ode")
# the etd tick loop (compiler/tickloop.c), linked into every library; its matrix-vector
# loops need -O3 to vectorise (2.1 against 9 us for 110 x 110, measured)
TICK_LOOP_CFLAGS = ("-O3", "-fPIC")
