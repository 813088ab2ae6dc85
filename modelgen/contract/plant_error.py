"""The error of the compiled plant's contract: a generated system, a manifest or a label that is not usable."""


class PlantError(ValueError):
    """A user-facing problem with a generated system or a name looked up in it (one line)."""
