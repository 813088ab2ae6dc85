"""The embedded default spacecraft: a UARS-like observatory."""

from pathlib import Path

DATA = Path(__file__).parent / "data"


def default_model() -> Path:
    return DATA / "uars" / "uars.toml"
