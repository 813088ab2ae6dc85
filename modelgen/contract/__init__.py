"""The typed contract between the compiler (csisynth.modelgen) and the runtime (csisynth).

Both import it; the runtime imports nothing else from the compiler. It holds the label
grammar (:class:`Label`), the vector layouts (:class:`SignalTable`), what the compiler
records about blocks, drivers and flexible bodies (descriptors), the toolchain facts
(:mod:`.toolchain`) and the :class:`Manifest` that carries them in ``manifest.json``.
"""

from csisynth.modelgen.contract import toolchain
from csisynth.modelgen.contract.descriptors import BlockDescriptor, DriverDescriptor, FlexibleBodyDescriptor
from csisynth.modelgen.contract.errors import PlantError
from csisynth.modelgen.contract.labels import Label, LabelError
from csisynth.modelgen.contract.manifest import MANIFEST_VERSION, BuildTiming, Manifest, ManifestError
from csisynth.modelgen.contract.tables import SignalEntry, SignalTable

__all__ = [
    "MANIFEST_VERSION",
    "BlockDescriptor",
    "BuildTiming",
    "DriverDescriptor",
    "FlexibleBodyDescriptor",
    "Label",
    "LabelError",
    "Manifest",
    "ManifestError",
    "PlantError",
    "SignalEntry",
    "SignalTable",
    "toolchain",
]
