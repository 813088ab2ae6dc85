"""Shared fixtures: generated systems are compiled once per test session."""

from __future__ import annotations

import pytest

from modelgen import codegen
from sim.plant import Plant


@pytest.fixture(scope="session")
def compile_plant(tmp_path_factory):
    """compile_plant(craft) -> Plant, generated into one session folder (cached by hash)."""
    root = tmp_path_factory.mktemp("generated")

    def build(craft):
        return Plant(codegen.generate(craft, root, log=lambda *_: None))

    return build
