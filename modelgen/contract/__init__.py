"""The typed contract between the compiler (csisynth.modelgen) and the runtime (csisynth).

Both import it; the runtime imports nothing else from the compiler. Its modules: the label
grammar (`labels.Label`), the vector layouts (`tables.SignalTable`), what the compiler records
about blocks, drivers and flexible bodies (`descriptors`), the toolchain facts (`toolchain`), the
`manifest.Manifest` that carries them in ``manifest.json``, and the error classes (`errors`).
Nothing is imported here, so that ``csi --help`` loads the error classes alone.
"""
