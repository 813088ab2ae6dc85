"""The compiler/runtime contract: the label grammar, the vector tables and the manifest."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import pytest

from csisynth.modelgen.contract.descriptors import BlockDescriptor, DriverDescriptor, FlexibleBodyDescriptor
from csisynth.modelgen.contract.errors import PlantError
from csisynth.modelgen.contract.labels import Label, LabelError
from csisynth.modelgen.contract.manifest import MANIFEST_VERSION, BuildTiming, Manifest, ManifestError
from csisynth.modelgen.contract.tables import SignalEntry, SignalTable
from csisynth.modelgen.description import spec
from csisynth.modelgen.embedded import default_model


@pytest.mark.parametrize(
    ("text", "name", "index"),
    [
        ("bus.rate", "bus.rate", None),
        ("bus.rate[2]", "bus.rate", 2),
        ("_x", "_x", None),
        ("a.b_1.c[10]", "a.b_1.c", 10),
    ],
)
def test_label_round_trip(text, name, index):
    label = Label.parse(text)
    assert (label.name, label.index) == (name, index)
    assert str(label) == text
    assert Label.parse(str(Label(name, index))) == label


@pytest.mark.parametrize(
    "text",
    ["", "bus rate", "bus..rate", "1bus.rate", "bus.rate.", "bus.rate[]", "bus.rate[-1]", "bus.rate[a]", "x[1]]"],
)
def test_malformed_label_is_one_line_naming_it(text):
    with pytest.raises(LabelError, match=r"invalid parameter label .*expected LABEL or LABEL\[INDEX\]") as info:
        Label.parse(text, "parameter")
    assert repr(text) in str(info.value) and "\n" not in str(info.value)
    assert isinstance(info.value, PlantError)


def test_label_refuses_a_bad_name_or_index():
    with pytest.raises(LabelError, match="invalid signal label 'a b'"):
        Label("a b")
    with pytest.raises(LabelError, match="invalid index -1"):
        Label("a", -1)
    assert Label.check_name("bus.rate") == "bus.rate"
    with pytest.raises(LabelError, match="invalid signal label 'bus.rate\\[0\\]'"):
        Label.check_name("bus.rate[0]")


def test_expansion_to_scalar_labels():
    assert Label.expand("bus.rate", 3) == ["bus.rate[0]", "bus.rate[1]", "bus.rate[2]"]
    assert Label.expand("mls.angle", 1) == ["mls.angle"]
    assert Label.expand("im.damping[3]", 1) == ["im.damping[3]"]  # a label that carries its index


def _table() -> SignalTable:
    return SignalTable(
        "parameter",
        (
            SignalEntry("bus.mass", 0, 1, "kg", (1300.0,)),
            SignalEntry("bus.center_of_mass", 1, 3, "m", (0.1, 0.2, 0.3)),
            SignalEntry("im.damping[3]", 4, 1, "1", (0.005,)),
        ),
    )


def test_table_finds_labels_and_components():
    t = _table()
    assert t.size == 5 and t.scalar_labels() == [
        "bus.mass",
        "bus.center_of_mass[0]",
        "bus.center_of_mass[1]",
        "bus.center_of_mass[2]",
        "im.damping[3]",
    ]
    assert t.index("bus.center_of_mass") == slice(1, 4) and t.index("bus.center_of_mass[2]") == 3
    assert t.index("im.damping[3]") == slice(4, 5) and t.scalar_index("im.damping[3]") == 4
    assert t.owner("bus.center_of_mass[1]").unit == "m"
    assert "bus.center_of_mass[1]" in t and "bus.mas" not in t and "a b" not in t
    assert list(t.vector({"bus.center_of_mass[1]": 5.0})) == [1300.0, 0.1, 5.0, 0.3, 0.005]
    with pytest.raises(PlantError, match="unknown parameter 'bus.mas'; did you mean bus.mass"):
        t.index("bus.mas")
    with pytest.raises(PlantError, match=r"'bus.center_of_mass\[3\]': index out of range \(size 3\)"):
        t.index("bus.center_of_mass[3]")
    with pytest.raises(PlantError, match="give a scalar parameter"):
        t.scalar_index("bus.center_of_mass")
    with pytest.raises(LabelError, match="invalid parameter label"):
        t.index("bus.center_of_mass[x]")


def test_table_refuses_gaps_and_repeats():
    with pytest.raises(PlantError, match="offset 2, expected 1"):
        SignalTable("state", (SignalEntry("a", 0, 1, ""), SignalEntry("b", 2, 1, "")))
    with pytest.raises(PlantError, match="labels repeat"):
        SignalTable("state", (SignalEntry("a", 0, 1, ""), SignalEntry("a", 1, 1, "")))
    with pytest.raises(PlantError, match="2 nominal values do not fit"):
        SignalEntry("a", 0, 3, "", (1.0, 2.0))


def _manifest() -> Manifest:
    return Manifest(
        system="demo",
        model_hash="ab" * 32,
        library="demo_abababababab.so",
        casadi_version="3.8.0",
        csisynth_version="0.1.0",
        source="demo.toml",
        second_order_terms=True,
        base_tick=0.128,
        states=SignalTable("state", (SignalEntry("bus.rate", 0, 3, "rad/s", (0.0, 0.0, 0.0)),)),
        discrete_states=SignalTable("discrete state", (SignalEntry("sel.mode", 0, 1, "1", (0.0,)),)),
        inputs=SignalTable("input", (SignalEntry("bus.torque", 0, 3, "N m", (0.0, 0.0, 0.0)),)),
        parameters=_table(),
        outputs=SignalTable("output", (SignalEntry("bus.rate", 0, 3, "rad/s"),)),
        flexible_bodies=(FlexibleBodyDescriptor("array", 2, (0.25, 1.1), (0.005, 0.01)),),
        blocks=(
            BlockDescriptor("sel", "mode_logic", 0.256, 2, ("coast", "burn")),
            BlockDescriptor("acs", "gain", 0.128, 1),
        ),
        drivers=(DriverDescriptor("mls_scan.axis0", "steps", (0.0, 2.048), 1.0, 65.536, 0.0),),
        c_bytes=1234,
        cflags=("-O2", "-fPIC"),
        timing=BuildTiming(0.3, 1.2, 28.0),
    )


def test_manifest_round_trip(tmp_path):
    m = _manifest()
    m.to_json(tmp_path / "manifest.json")
    back = Manifest.from_json(tmp_path / "manifest.json")
    assert back == m
    assert back.parameters.index("bus.center_of_mass[1]") == 2  # tables work after reading
    assert back.blocks[0].modes == ("coast", "burn") and back.blocks[1].switch == "acs.enabled"
    assert back.drivers[0].scale == "mls_scan.axis0.scale"
    data = json.loads((tmp_path / "manifest.json").read_text())
    assert data["manifest_version"] == MANIFEST_VERSION
    assert "nominal" not in data["outputs"][0]  # outputs carry no nominal values
    assert not (tmp_path / "manifest.json.tmp").exists()


def _written(tmp_path, change) -> str:
    data = _manifest().to_data()
    change(data)
    path = tmp_path / "manifest.json"
    path.write_text(json.dumps(data))
    return path


@pytest.mark.parametrize("version", [1, MANIFEST_VERSION + 1, None, "2"])
def test_manifest_of_another_version_is_refused(tmp_path, version):
    path = _written(tmp_path, lambda d: d.update(manifest_version=version))
    with pytest.raises(ManifestError, match=f"manifest version {version!r} not supported") as info:
        Manifest.from_json(path)
    assert str(info.value).startswith(str(path)) and "\n" not in str(info.value)
    assert isinstance(info.value, PlantError)


@pytest.mark.parametrize(
    ("change", "problem"),
    [
        (lambda d: d.pop("library"), 'missing value for field "library"'),
        (lambda d: d.update(base_tick="fast"), 'field "base_tick"'),
        (lambda d: d.update(surprise=1), '"surprise"'),
        (lambda d: d["blocks"][0].update(ticks=2.5), 'field "blocks.ticks"'),
        (lambda d: d.update(states={"bus.rate": 3}), "states is not a list of entries"),
        (lambda d: d["states"][0].update(size="3"), "states\\[0\\]: .*size"),
        (lambda d: d["parameters"][1].update(offset=7), "parameter 'bus.center_of_mass': offset 7, expected 1"),
        (lambda d: d["outputs"][0].update(label="bus rate"), "invalid signal label 'bus rate'"),
    ],
)
def test_malformed_manifest_is_one_line_naming_the_file(tmp_path, change, problem):
    path = _written(tmp_path, change)
    with pytest.raises(ManifestError, match=problem) as info:
        Manifest.from_json(path)
    assert str(info.value).startswith(f"{path}: malformed manifest") and "\n" not in str(info.value)


def test_unreadable_manifest(tmp_path):
    (tmp_path / "manifest.json").write_text("{")
    with pytest.raises(ManifestError, match="unreadable manifest"):
        Manifest.from_json(tmp_path / "manifest.json")
    with pytest.raises(ManifestError, match="no manifest here"):
        Manifest.from_json(tmp_path / "nowhere.json")
    (tmp_path / "list.json").write_text("[]")
    with pytest.raises(ManifestError, match="not a JSON object"):
        Manifest.from_json(tmp_path / "list.json")


def test_replace_keeps_a_valid_manifest(tmp_path):
    m = replace(_manifest(), model_hash="0" * 64)
    m.to_json(tmp_path / "m.json")
    assert Manifest.from_json(tmp_path / "m.json").model_hash == "0" * 64


def test_runtime_imports_only_the_contract_from_the_compiler():
    code = (
        "import sys\n"
        "import csisynth.runtime.plant, csisynth.runtime.run, csisynth.analysis.linear\n"
        "print('\\n'.join(m for m in sys.modules if m.startswith('csisynth.modelgen.')))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    assert "csisynth.modelgen.contract.manifest" in out  # the check sees the imports
    assert [
        m for m in out if m != "csisynth.modelgen.contract" and not m.startswith("csisynth.modelgen.contract.")
    ] == []


def test_the_compiled_model_has_the_switches_its_descriptors_name(uars_plant):
    """The compiler and the runtime agree on the blocks, their switches and the drivers' scales."""
    craft = spec.load(default_model())
    assert [(b.name, b.kind, b.period) for b in uars_plant.blocks] == [(b.name, b.kind, b.period) for b in craft.blocks]
    for b, described in zip(uars_plant.blocks, craft.blocks):
        assert (b.switch in uars_plant.parameters) == bool(described.drives)  # a switch where it drives the plant
        assert b.ticks == round(b.period / uars_plant.base_tick)
        assert b.modes == (tuple(described.settings["modes"]) if b.kind == "mode_logic" else ())
    steps = [d for d in uars_plant.drivers if d.kind == "steps"]
    assert steps and all(d.scale in uars_plant.parameters for d in steps)
    assert any(b.switch in uars_plant.parameters for b in uars_plant.blocks)
