"""The typed contract between the compiler (csisynth.modelgen) and the runtime (csisynth).

Both import it; the runtime imports nothing else from the compiler. It holds the label
grammar (:class:`Label`), the vector layouts (:class:`SignalTable`), what the compiler
records about blocks, drivers and flexible bodies (descriptors), the toolchain facts
(:mod:`.toolchain`), the :class:`Manifest` that carries them in ``manifest.json``, and the
error classes (:mod:`.errors`).

The names load on first use (PEP 562): ``csi --help`` imports the error classes alone.
"""

from __future__ import annotations

import importlib

_WHERE = {
    "MANIFEST_VERSION": "manifest",
    "BlockDescriptor": "descriptors",
    "BuildTiming": "manifest",
    "DriverDescriptor": "descriptors",
    "FlexibleBodyDescriptor": "descriptors",
    "Label": "labels",
    "LabelError": "labels",
    "Manifest": "manifest",
    "ManifestError": "manifest",
    "PlantError": "errors",
    "SignalEntry": "tables",
    "SignalTable": "tables",
}
__all__ = [*sorted(_WHERE), "toolchain"]


def __getattr__(name: str):
    if name == "toolchain":
        return importlib.import_module(f"{__name__}.toolchain")
    if name not in _WHERE:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{_WHERE[name]}"), name)
    globals()[name] = value  # once loaded, an ordinary attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
