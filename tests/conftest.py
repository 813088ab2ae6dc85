"""Shared fixtures: generated systems are compiled once per test session."""

from __future__ import annotations

from pathlib import Path

import pytest

from csisynth.modelgen.compiler import codegen
from csisynth.modelgen.description import spec
from csisynth.modelgen.embedded import default_model
from csisynth.runtime.plant import Plant
from csisynth.runtime.scenario import named_scenario
from csisynth.runtime.session import run_scenario

GENERATED = Path(__file__).resolve().parents[1] / "generated"


@pytest.fixture(scope="session")
def compile_plant(tmp_path_factory):
    """compile_plant(craft) -> Plant, generated once per session into a folder of the model's own
    hash (test models share names: "observatory" has many variants, and one folder per name would
    synthesise and generate a variant again, 1 to 2 s, each time another one came in between); the
    objects go to the object cache of generated/, so that a later session compiles only the test
    models whose code changed."""
    root = tmp_path_factory.mktemp("generated")

    def build(craft):
        folder = root / codegen.fingerprint(craft)[:16]
        return Plant(codegen.generate(craft, folder, log=lambda *_: None, cache=GENERATED / codegen.OBJECT_CACHE))

    return build


@pytest.fixture(scope="session")
def uars_plant():
    """The embedded UARS model from generated/ (what `make generate` built; rebuilt if stale)."""
    return Plant(codegen.generate(spec.load(default_model()), GENERATED, log=lambda *_: None))


@pytest.fixture(scope="session")
def uars_result(uars_plant, tmp_path_factory):
    """uars_result(name) -> the result file of the embedded UARS scenario ``name`` at full length,
    simulated once per test session (several tests read the long runs)."""

    folder, done = tmp_path_factory.mktemp("uars_runs"), {}

    def result(name: str) -> Path:
        if name not in done:
            path = folder / f"{name}.h5"
            run_scenario(uars_plant, named_scenario(default_model(), name), path, progress=False, log=lambda *_: None)
            done[name] = path
        return done[name]

    return result
