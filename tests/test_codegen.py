"""The compiled C equals the symbolic graph; generation is keyed by the model hash."""

from __future__ import annotations

import subprocess
from dataclasses import replace

import casadi as ca
import numpy as np
import pytest
from models import observatory

from csisynth.modelgen.compiler import codegen, synthesis
from csisynth.modelgen.compiler.codegen import fingerprint
from csisynth.modelgen.contract import toolchain
from csisynth.modelgen.contract.errors import ToolchainError
from csisynth.modelgen.contract.manifest import Manifest
from csisynth.modelgen.description.spec import Block
from csisynth.runtime.plant import Plant, PlantError


@pytest.fixture(scope="module")
def craft():
    return observatory()


def test_compiled_equals_symbolic(craft, compile_plant):
    plant = compile_plant(craft)
    system = synthesis.synthesise(craft)
    args = system.args()
    sym_ode = ca.Function("s_ode", args, [system.xdot])
    sym_y = ca.Function("s_y", args, [system.y])
    sym_M = ca.Function("s_M", args, [system.mass_matrix])
    saved_y = plant.output_graph  # the serialised graph that sim differentiates
    sampled_xdot = plant.function("outputs").slice("xdot", list(range(5)), [1])  # the etd loop's f0
    rng = np.random.default_rng(7)
    for _ in range(20):
        t = rng.uniform(0, 100)
        x = rng.normal(scale=0.3, size=plant.states.size)
        x[3:7] /= np.linalg.norm(x[3:7])
        zd = rng.normal(size=plant.discrete.size)
        u = rng.normal(size=plant.inputs.size)
        # parameters perturbed around nominal, so that masses stay physical
        p = plant.parameters.nominal() * (1 + 0.05 * rng.normal(size=plant.parameters.size))
        for compiled, symbolic in (
            (plant.xdot(t, x, zd, u, p), sym_ode(t, x, zd, u, p)),
            (plant.y(t, x, zd, u, p), sym_y(t, x, zd, u, p)),
            (plant.mass_matrix(t, x, zd, u, p), sym_M(t, x, zd, u, p)),
            (plant.y(t, x, zd, u, p), saved_y(t, x, zd, u, p)),
            (np.array(sampled_xdot(t, x, zd, u, p)).ravel(), sym_ode(t, x, zd, u, p)),
        ):
            symbolic = np.array(symbolic).reshape(np.shape(compiled))
            # the C code and CasADi's virtual machine run the same operations in the same
            # order; 1e-12 relative leaves room only for libm differences in sin/cos
            assert np.allclose(compiled, symbolic, rtol=1e-12, atol=1e-12 * np.max(np.abs(symbolic)))


def test_manifest_describes_the_system(craft, compile_plant):
    plant = compile_plant(craft)
    m = plant.manifest
    assert m.casadi_version == ca.__version__
    assert [b.name for b in m.flexible_bodies] == ["boom", "array"]
    assert m.flexible_bodies[0].modes == 3
    np.testing.assert_allclose(m.flexible_bodies[0].frequencies_hz, craft.flexible_bodies[0].modal.frequency)
    assert plant.states.entry("bus.rate").unit == "rad/s"
    assert plant.outputs.entry("system.angular_momentum").size == 3
    assert plant.parameters.entry("boom.damping[0]").unit == "1"
    p = plant.parameters.vector({"boom.damping[0]": 0.25, "bus.center_of_mass[2]": 0.5})
    assert p[plant.parameters.index("boom.damping[0]")] == 0.25  # a label that carries its index
    assert p[plant.parameters.index("bus.center_of_mass[2]")] == 0.5
    assert plant.inputs.entry("gimbal.axis1.torque").unit == "N m"


def test_unchanged_model_is_not_regenerated_changed_one_is(tmp_path):
    small = replace(observatory(), flexible_bodies=(), joints=(), rigid_bodies=(), instruments=())
    messages = []
    first = codegen.generate(small, tmp_path, log=messages.append)
    lib = Manifest.from_json(first / "manifest.json").library
    mtime = (first / lib).stat().st_mtime_ns
    codegen.generate(small, tmp_path, log=messages.append)
    assert "up to date" in messages[-1]
    assert (first / lib).stat().st_mtime_ns == mtime
    heavier = replace(small, bus=replace(small.bus, mass=1300.0))
    codegen.generate(heavier, tmp_path, log=messages.append)
    lib2 = Manifest.from_json(first / "manifest.json").library
    assert lib2 != lib and not (first / lib).exists()


def test_a_block_change_compiles_only_the_units_it_changes(tmp_path):
    """The C text of a unit carries no model hash, so that a change that leaves a unit's code as
    it was reuses its object from the cache: a sampled block's period changes the discrete update
    only (the plant sees the block through its held output, in the same place of zd)."""
    gain = Block("acs", "gain", 0.128, ("bus.attitude",), ("rw_x.torque",), {"gain": [[-5.0, 0.0, 0.0]]})
    small = replace(observatory(), flexible_bodies=(), joints=(), rigid_bodies=(), instruments=(), blocks=(gain,))
    slower = replace(small, blocks=(replace(gain, period=0.256),))
    messages = []
    codegen.generate(small, tmp_path, log=messages.append)
    assert "(7 compiled, 0 objects from the cache)" in messages[-1]  # 5 units, the two loops
    d = codegen.generate(slower, tmp_path, log=messages.append)
    assert "(1 compiled, 6 objects from the cache)" in messages[-1]
    manifest = Manifest.from_json(d / "manifest.json")
    assert [s.functions for s in manifest.sources if s.file == "observatory_update.c"] == [("update",)]
    assert sorted(name for s in manifest.sources for name in s.functions) == [
        "fwd1_ode",
        "fwd1_plant_ode",
        "mass_matrix",
        "ode",
        "outputs",
        "plant_mass",
        "plant_ode",
        "plant_outputs",
        "update",
    ]
    # the library of cached and new objects is the changed model's: its update holds the
    # block's output over two ticks (the one computed at tick 0 is kept at tick 1)
    plant, system = Plant(d), synthesis.synthesise(slower)
    rng = np.random.default_rng(3)
    x = plant.states.nominal() + 0.1 * rng.normal(size=plant.states.size)
    zd, u, p = rng.normal(size=plant.discrete.size), plant.inputs.nominal(), plant.parameters.nominal()
    symbolic = ca.Function("u", [system.t, system.tick, *system.args()[1:]], [system.z_next])
    for tick in (0.0, 1.0):
        # same operations in the same order: equal to rounding
        assert np.allclose(
            plant.update(0.0, tick, x, zd, u, p), np.array(symbolic(0.0, tick, x, zd, u, p)).ravel(), 0, 1e-12
        )
    assert not np.allclose(plant.update(0.0, 1.0, x, zd, u, p), plant.update(0.0, 0.0, x, zd, u, p))


def test_a_block_structure_change_leaves_the_plant_code_as_it_was(tmp_path):
    """The plant's units (its outputs and ode, their forward derivative, its mass matrix) do not
    depend on the blocks: a block that reads another input and a new block (with states of its own
    and an alias of its output) recompile the wiring and the discrete update only, and the library
    of cached and new objects computes the changed model's equations."""
    gain = Block("acs", "gain", 0.128, ("bus.attitude",), ("rw_x.torque",), {"gain": [[-5.0, 0.0, 0.0]]})
    small = replace(observatory(), flexible_bodies=(), joints=(), rigid_bodies=(), instruments=(), blocks=(gain,))
    wider = replace(gain, inputs=("bus.attitude", "bus.rate"), settings={"gain": [[-5.0, 0.0, 0.0, -1.0, 0.0, 0.0]]})
    lag = Block("lag", "digital_delay", 0.256, ("bus.rate[1]",), (), {"samples": 2})
    # continuous: a first-order filter of the delayed rate, with its state in x, driving the plant
    filt = Block(
        "filt", "state_space", 0.0, ("lag.output",), ("rw_y.torque",), {"a": [[-2.0]], "b": [[2.0]], "c": [[-0.5]]}
    )
    changed = replace(small, blocks=(wider, lag, filt), aliases=(("filt_out", "filt.output[0]"),))
    messages = []
    codegen.generate(small, tmp_path, log=messages.append)
    d = codegen.generate(changed, tmp_path, log=messages.append)
    assert "(2 compiled, 5 objects from the cache)" in messages[-1]
    plant, system = Plant(d), synthesis.synthesise(changed)
    assert "filt_out" in [e.label for e in plant.outputs.entries]
    assert [e.label for e in plant.states.entries if e.label.startswith("filt.")]  # the filter's state
    args = system.args()
    sym = ca.Function("s", args, [system.xdot, system.y, system.mass_matrix])
    rng = np.random.default_rng(5)
    for _ in range(5):
        x = plant.states.nominal() + 0.1 * rng.normal(size=plant.states.size)
        zd, u = rng.normal(size=plant.discrete.size), rng.normal(size=plant.inputs.size)
        p = plant.parameters.nominal() * (1 + 0.05 * rng.normal(size=plant.parameters.size))
        xdot, y, mass = (np.array(v) for v in sym(1.0, x, zd, u, p))
        # the same operations as the graph's, grouped differently by the calls: equal to rounding
        for compiled, symbolic in (
            (plant.xdot(1.0, x, zd, u, p), xdot.ravel()),
            (plant.y(1.0, x, zd, u, p), y.ravel()),
            (plant.mass_matrix(1.0, x, zd, u, p), mass),
        ):
            assert np.allclose(compiled, symbolic, rtol=1e-12, atol=1e-12 * np.max(np.abs(symbolic)))


def test_stale_library_is_refused(tmp_path):
    small = replace(observatory(), flexible_bodies=(), joints=(), rigid_bodies=(), instruments=())
    d = codegen.generate(small, tmp_path, log=lambda *_: None)
    manifest = Manifest.from_json(d / "manifest.json")
    replace(manifest, model_hash="0" * 64).to_json(d / "manifest.json")
    with pytest.raises(PlantError, match="not of this manifest"):
        Plant(d)


def test_a_library_built_with_fma_is_refused_on_a_processor_without(tmp_path, monkeypatch):
    small = replace(observatory(), flexible_bodies=(), joints=(), rigid_bodies=(), instruments=())
    d = codegen.generate(small, tmp_path, log=lambda *_: None)
    manifest = Manifest.from_json(d / "manifest.json")
    replace(manifest, cflags=("-O2", "-fPIC", "-mfma")).to_json(d / "manifest.json")  # as built on a processor with it
    if toolchain.fma_flags():
        Plant(d)  # loads where the processor has it
    monkeypatch.setattr(toolchain, "fma_flags", lambda: ())
    with pytest.raises(PlantError, match="fused multiply-add, which this one lacks; regenerate"):
        Plant(d)


def test_missing_compiler_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "no-such-cc")
    monkeypatch.setenv("PATH", str(tmp_path))
    small = replace(observatory(), flexible_bodies=(), joints=(), rigid_bodies=(), instruments=())
    with pytest.raises(ToolchainError, match="no C compiler found"):
        codegen.generate(small, tmp_path / "gen", log=lambda *_: None)


def test_fingerprint_ignores_last_bit_noise_but_not_changes():
    """Values derived from the modal files differ in their last bits with the BLAS threading;
    the same model must not look changed (it would regenerate for nothing), a real change must."""

    craft = observatory()
    boom = craft.flexible_bodies[0]
    noisy = replace(boom.modal, rotation_participation=boom.modal.rotation_participation * (1 + 1e-13))
    same = replace(
        craft,
        flexible_bodies=(replace(boom, modal=noisy), *craft.flexible_bodies[1:]),
        bus=replace(craft.bus, mass=craft.bus.mass * (1 + 1e-14)),
    )
    assert fingerprint(same) == fingerprint(craft)
    changed = replace(craft, bus=replace(craft.bus, mass=craft.bus.mass * (1 + 1e-3)))
    assert fingerprint(changed) != fingerprint(craft)


def test_plant_key_covers_the_mechanics_exactly_and_not_the_blocks():
    """The stored plant C text is reused by this key: any change of the mechanics, to the last bit,
    gives another key; the blocks and aliases do not enter it."""
    craft = observatory()
    key = codegen.plant_key(craft)
    gain = Block("acs", "gain", 0.128, ("bus.attitude",), ("rw_x.torque",), {"gain": [[-5.0, 0.0, 0.0]]})
    assert codegen.plant_key(replace(craft, blocks=(gain,), aliases=(("acs_out", "acs.output[0]"),))) == key
    assert codegen.plant_key(replace(craft, bus=replace(craft.bus, mass=np.nextafter(craft.bus.mass, 2e4)))) != key


def test_work_sizes_are_read_from_casadis_generated_c_or_refused_in_one_line(tmp_path):
    """The stub of the plant declares what its generated C declares: a stub made from CasADi's own C of
    a function gives casadi.external the same work sizes, sparsity and names as that C compiled; a C
    file in a layout csisynth does not know is a ToolchainError (exit 1), not a traceback."""
    x = ca.SX.sym("x", 3)
    f = ca.Function("probe_f", [x], [ca.sin(x) * ca.dot(x, x)])
    gen = ca.CodeGenerator("probe_f.c")
    gen.add(f)
    gen.generate(str(tmp_path) + "/")
    source, lib = tmp_path / "probe_f.c", tmp_path / "probe_f.so"
    subprocess.run([codegen.find_compiler(), "-shared", "-fPIC", str(source), "-o", str(lib)], check=True)
    stub_text = codegen._plant_stub_source([f], {"probe_f": codegen._work_sizes(source, "probe_f")})
    stub = ca.external("probe_f", str(codegen._compile_stub(stub_text, tmp_path / "stub")))
    compiled = ca.external("probe_f", str(lib))
    for size in ("sz_arg", "sz_res", "sz_iw", "sz_w"):
        assert getattr(stub, size)() == getattr(compiled, size)(), size
    assert stub.sparsity_out(0) == compiled.sparsity_out(0) and stub.name_in(0) == compiled.name_in(0)
    source.write_text("int probe_f_work(void) { return 0; }\n")
    with pytest.raises(ToolchainError, match="probe_f_work"):
        codegen._work_sizes(source, "probe_f")
