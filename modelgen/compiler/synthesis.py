"""Model synthesis: the mechanics and every controller block combined into one System.

The System has continuous states x, discrete states z (block states and held block
outputs), external inputs u, parameters p and outputs y, each labelled
``subassembly.signal``. Plant inputs driven by a block are replaced by the block's
output (held, or an expression of t, x and inputs for the analog delay, the stepper and
continuous blocks); the remaining plant inputs stay external inputs. Continuous blocks add
their states to x after the mechanical states.

The linear analyses linearise the System with its quantisers and rate-commanded steppers under
their linear surrogates (`LinearSurrogate`; the blocks' `linear_update` and `linear_output`):
a quantiser's rounding and a stepper's pulse start times have zero or no derivative, which
would open every loop through them. The sensed update (a perturbation on every reading, for
margins at sensors) is built with the surrogates too; the simulation never sees them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import casadi as ca

from csisynth.modelgen.blocks import BlockKind, Clock, build_block
from csisynth.modelgen.contract.descriptors import BlockDescriptor, DriverDescriptor, block_switch
from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.contract.labels import Label, LabelError
from csisynth.modelgen.contract.tables import SignalEntry, SignalTable
from csisynth.modelgen.description.spec import Spacecraft
from csisynth.modelgen.equations import eom
from csisynth.modelgen.equations.symbols import Output, SymbolTable


@dataclass
class PlantPart:
    """The mechanics of a System apart from its blocks.

    The plant's states and parameters are the first ``n_x`` of x and the first ``n_p`` of p;
    ``u`` are all its inputs (driven by blocks or external). ``xdot``, ``y`` and ``mass_matrix``
    are in (t, x[:n_x], u, p[:n_p]); ``u_value``, ``block_y`` and ``block_xdot`` are in the
    System's (t, x, z, u, p).

    Attributes
    ----------
    x, u, p : ca.SX
        The plant's state, input and parameter symbols.
    xdot, y, mass_matrix : ca.SX
        Its state derivative, outputs (the System's first outputs, in order) and mass matrix.
    u_value : ca.SX
        Its inputs as the blocks and the external inputs drive them.
    block_y : ca.SX
        The System's outputs after the plant's, before the aliases: the blocks' outputs.
    block_xdot : ca.SX
        The derivative of the continuous blocks' states (the System's states after the plant's).
    alias_rows : tuple of int
        The rows of ``[y; block_y]`` that the aliases (the System's last outputs) repeat.
    """

    x: ca.SX
    u: ca.SX
    p: ca.SX
    xdot: ca.SX
    y: ca.SX
    mass_matrix: ca.SX
    u_value: ca.SX
    block_y: ca.SX
    block_xdot: ca.SX
    alias_rows: tuple[int, ...]


@dataclass
class LinearSurrogate:
    """What the linear analyses linearise (every expression in the System's (t, x, z, u, p)): the System
    with each block of ``blocks`` under its linear surrogate (`BlockKind.linear_update`,
    `BlockKind.linear_output`); the System itself when ``blocks`` is empty.

    Attributes
    ----------
    blocks : dict of str to str
        The blocks under a surrogate, and what it is in words.
    xdot, y : ca.SX
        The state derivative and the outputs (all the System's, its aliases last).
    z_next : ca.SX
        The discrete update.
    """

    blocks: dict[str, str]
    xdot: ca.SX
    y: ca.SX
    z_next: ca.SX = field(default_factory=lambda: ca.SX(0, 1))


@dataclass
class System:
    """One synthesised system; every expression is in terms of (t, x, z, u, p)."""

    name: str
    t: ca.SX
    x: SymbolTable
    z: SymbolTable
    u: SymbolTable
    p: SymbolTable
    xdot: ca.SX
    outputs: list[Output]
    z_next: ca.SX
    tick: ca.SX
    mass_matrix: ca.SX
    blocks: list[BlockDescriptor] = field(default_factory=list)
    drivers: list[DriverDescriptor] = field(default_factory=list)
    base_tick: float = 0.128
    plant: PlantPart | None = None
    # the update with a perturbation d added to the sampled blocks' inputs (their readings, as they read
    # them, in manifest block order): what a loop broken at a sensor output needs (`sensed_update`)
    reading_perturbation: ca.SX = field(default_factory=lambda: ca.SX(0, 1))
    z_next_sensed: ca.SX = field(default_factory=lambda: ca.SX(0, 1))
    readings: ca.SX = field(default_factory=lambda: ca.SX(0, 1))
    # the System under the blocks' linear surrogates, for the linear analyses
    linear: LinearSurrogate | None = None

    @property
    def y(self) -> ca.SX:
        return ca.vertcat(*[o.expr for o in self.outputs])

    def output_table(self) -> SignalTable:
        entries, offset = [], 0
        for o in self.outputs:
            entries.append(SignalEntry(o.label, offset, int(o.expr.shape[0]), o.unit, (), o.description))
            offset += int(o.expr.shape[0])
        return SignalTable("output", tuple(entries))

    def args(self):
        return [self.t, self.x.vector, self.z.vector, self.u.vector, self.p.vector]


def _label(ref: str) -> Label | None:
    """The label ``ref``, or None if malformed (which :func:`_resolve` reports)."""
    try:
        return Label.parse(ref)
    except LabelError:
        return None


def _resolve(source: str, key: str, ref: str, signals: dict[str, ca.SX]) -> ca.SX:
    label = _label(ref)
    if label is None or label.name not in signals:
        close = [s for s in signals if (label.name if label else ref).split(".")[0] in s][:5]
        hint = f" (known: {', '.join(close)})" if close else ""
        raise ModelError(source, key, f"unknown signal {ref!r}{hint}")
    sig = signals[label.name]
    if label.index is None:
        return sig
    i = label.index
    if i >= sig.shape[0]:
        raise ModelError(source, key, f"{ref!r}: index {i} out of range (size {sig.shape[0]})")
    return sig[i]


def synthesise(craft: Spacecraft) -> System:
    """Build the System of a spacecraft: mechanics, blocks, wiring, outputs."""
    t = ca.SX.sym("t")
    x, z, u, p = (SymbolTable(k) for k in ("state", "discrete state", "input", "parameter"))
    mech = eom.build(craft, t, x, u, p)
    plant_x, plant_u, plant_p = x.vector, u.vector, p.vector  # before the blocks add theirs
    src, h = craft.source, craft.base_tick

    # blocks in dependency order, so that each knows its inputs; expressions here are in
    # the plant-input symbols, replaced below by what drives them
    signals = {o.label: o.expr for o in mech.outputs}
    index = {blk.name: i for i, blk in enumerate(craft.blocks)}
    models: dict[str, BlockKind] = {}
    inputs: dict[str, ca.SX] = {}
    read_labels: dict[str, tuple[str, ...]] = {}  # the scalar labels of each block's inputs
    block_outputs: list[Output] = []
    linear_outputs: dict[str, ca.SX] = {}  # each block's output under its linear surrogate
    surrogates: dict[str, str] = {}  # the blocks whose linear surrogate the linear analyses use, in words
    for name in _dependency_order(craft, src):
        i, blk = index[name], craft.blocks[index[name]]
        parts = [_resolve(src, f"block[{i}].inputs", r, signals) for r in blk.inputs]
        inp = ca.vertcat(*parts) if parts else ca.SX(0, 1)
        read_labels[name] = tuple(s for r, part in zip(blk.inputs, parts) for s in Label.expand(r, int(part.shape[0])))
        unit = _drive_unit(blk.drives, mech.plant_inputs)
        bm = build_block(src, f"block[{i}]", blk, int(inp.shape[0]), x, z, p, h, unit)
        models[name], inputs[name] = bm, inp
        driving = f", driving {_listed(blk.drives)}" if blk.drives else ""
        outs = [
            Output(f"{name}.output", bm.output(inp, t), unit, bm.describe(f"output{driving}")),
            *bm.extra_outputs(t),
        ]
        block_outputs += outs
        signals.update({o.label: o.expr for o in outs})
        linear_outputs[name] = outs[0].expr
        if bm.surrogate:
            # a surrogate output is held over the block's period only if what it reads is (held block
            # outputs, parameters); a block reading the plant's state or inputs keeps its exact laws
            surrogate_output = bm.linear_output(inp, t)
            if not ca.depends_on(surrogate_output, ca.vertcat(x.vector, u.vector)):
                surrogates[name] = bm.surrogate
                linear_outputs[name] = surrogate_output

    # plant inputs driven by blocks are replaced by the blocks' outputs
    driven_sym, driven_val, driven_linear = [], [], []
    driven: set[str] = set()
    plant_in = {label: sym for label, (sym, _) in mech.plant_inputs.items()}
    for i, blk in enumerate(craft.blocks):
        targets = [(r, _resolve(src, f"block[{i}].drives", r, plant_in)) for r in blk.drives]
        width = sum(int(s.shape[0]) for _, s in targets)
        out, out_linear = signals[f"{blk.name}.output"], linear_outputs[blk.name]
        if targets and width != out.shape[0]:
            raise ModelError(src, f"block[{i}].drives", f"{width} plant inputs driven by {out.shape[0]} block outputs")
        # <block>.enabled (1 or 0) switches the block's commands to the plant
        switch = f"{blk.name}: switch of its commands to the plant (1 on, 0 off)"
        enabled = p.scalar(block_switch(blk.name), "1", 1.0, switch) if targets else None
        k = 0
        for ref, sym in targets:
            if ref in driven:
                raise ModelError(src, f"block[{i}].drives", f"plant input {ref!r} is driven twice")
            driven.add(ref)
            for j in range(sym.shape[0]):
                driven_sym.append(sym[j])
                driven_val.append(enabled * out[k])
                driven_linear.append(enabled * out_linear[k])
                k += 1
    u_ext = SymbolTable("input")
    ext_sym, ext_val = [], []
    for sig, sym in zip(u.signals, u.symbols):
        scalars = sig.scalar_labels()
        if sig.label in driven or all(s in driven for s in scalars):
            continue
        # a partly driven input stays external; its driven components ignore the external value
        new = u_ext.add(sig.label, sig.size, sig.unit, 0.0, sig.description)
        for j in range(sig.size):
            if scalars[j] not in driven:
                ext_sym.append(sym[j])
                ext_val.append(new[j])
    old = ca.vertcat(*driven_sym, *ext_sym)
    if old.shape[0]:
        new_val = _resolve_feedthrough(src, craft, driven_sym, driven_val, ext_sym, ext_val)
        new_linear = _resolve_feedthrough(src, craft, driven_sym, driven_linear, ext_sym, ext_val)

    def wire(expr):
        return ca.substitute([expr], [old], [new_val])[0] if old.shape[0] else expr

    def wire_linear(expr):
        """``expr`` with the plant inputs driven by the blocks' linear surrogates."""
        return ca.substitute([expr], [old], [new_linear])[0] if old.shape[0] and surrogates else wire(expr)

    continuous = [bm.derivative(inputs[name]) for name, bm in models.items() if bm.xc.shape[0]]
    xdot = wire(ca.vertcat(mech.xdot, *continuous))
    outputs = [o._replace(expr=wire(o.expr)) for o in mech.outputs + block_outputs]
    linear_block_outputs = [
        o._replace(expr=linear_outputs[o.label.removesuffix(".output")]) if o.label.endswith(".output") else o
        for o in block_outputs
    ]
    alias_rows = _alias_rows(craft, outputs)
    y_linear = ca.vertcat(*[wire_linear(o.expr) for o in mech.outputs + linear_block_outputs])
    linear = LinearSurrogate(
        surrogates,
        wire_linear(ca.vertcat(mech.xdot, *continuous)) if surrogates else xdot,
        # the aliases too, as the outputs graph repeats them: linear_outputs has its rows
        ca.vertcat(y_linear, y_linear[list(alias_rows)]) if alias_rows else y_linear,
    )
    aliases = _aliases(craft, outputs)
    outputs += aliases
    mass_matrix = wire(mech.mass_matrix)
    plant = PlantPart(
        plant_x,
        plant_u,
        plant_p,
        mech.xdot,
        ca.vertcat(*[o.expr for o in mech.outputs]),
        mech.mass_matrix,
        wire(plant_u),
        ca.vertcat(*[wire(o.expr) for o in block_outputs]),
        wire(ca.vertcat(*continuous)) if continuous else ca.SX(0, 1),
        alias_rows,
    )

    # discrete update in dependency order, each block gated by its sampling instants
    tick = ca.SX.sym("tick")
    args = [t, x.vector, z.vector, u_ext.vector, p.vector]
    z_cur = z_sensed = z.vector
    z_labels = z.describe()
    clock = Clock(t, tick, h)
    perturbation, readings = {}, {}
    for name, bm in models.items():
        if not bm.sampled:
            continue
        read = ca.Function("inp", args, [wire(inputs[name])])
        inp = read(t, x.vector, z_cur, u_ext.vector, p.vector)
        z_next = bm.update(inp, clock)
        perturbation[name] = ca.SX.sym(f"{name}.d", inp.shape[0])
        # the sensed update is the linear analyses': the blocks' linear surrogates, read as they drive
        read_linear = ca.Function("inp_linear", args, [wire_linear(inputs[name])])
        readings[name] = read_linear(t, x.vector, z_sensed, u_ext.vector, p.vector)
        update = bm.linear_update if name in surrogates else bm.update
        z_sensed_next = update(readings[name] + perturbation[name], clock)
        if bm.ticks(h) > 1:
            z_next = ca.if_else(ca.fmod(tick, bm.ticks(h)) == 0, z_next, bm.z)
            z_sensed_next = ca.if_else(ca.fmod(tick, bm.ticks(h)) == 0, z_sensed_next, bm.z)
        z_cur = _assign(z_cur, z_labels, name, z_next)
        z_sensed = _assign(z_sensed, z_labels, name, z_sensed_next)
    sensed = [b.name for b in craft.blocks if b.name in perturbation]  # manifest order
    blocks = [
        BlockDescriptor(
            b.name,
            b.kind,
            b.period,
            round(b.period / h),
            tuple(b.settings["modes"]) if b.kind == "mode_logic" else (),
            float(b.settings["step_time"]) if b.kind == "stepper" else 0.0,
            read_labels[b.name] if b.name in perturbation else (),
            surrogates.get(b.name, ""),
            float(b.settings["delay"]) if b.kind == "analog_delay" else 0.0,
        )
        for b in craft.blocks
    ]
    if perturbation:
        d = ca.vertcat(*perturbation.values())
        linear.z_next = ca.substitute([z_sensed], [d], [ca.SX.zeros(d.shape)])[0]
    else:
        linear.z_next = z_cur
    drivers = [
        DriverDescriptor(lab, d.kind, tuple(d.times), d.step_time, d.period, d.t0) for lab, d in mech.breakpoints
    ]
    return System(
        craft.name,
        t,
        x,
        z,
        u_ext,
        p,
        xdot,
        outputs,
        z_cur,
        tick,
        mass_matrix,
        blocks,
        drivers,
        h,
        plant,
        ca.vertcat(*(perturbation[b] for b in sensed)),
        z_sensed,
        ca.vertcat(*(readings[b] for b in sensed)),
        linear,
    )


def _resolve_feedthrough(src, craft, driven_sym, driven_val, ext_sym, ext_val) -> ca.SX:
    """Values of the driven and external plant inputs in (t, x, zd, u, p): a block output
    may read a plant output that itself depends on a driven plant input (a continuous
    block with direct feedthrough); substitute until no driven input is left."""
    syms, vals = ca.vertcat(*driven_sym), ca.vertcat(*driven_val)
    if ext_sym:
        vals = ca.substitute([vals], [ca.vertcat(*ext_sym)], [ca.vertcat(*ext_val)])[0]
    for _ in range(len(craft.blocks) + 1):
        if not syms.shape[0] or not ca.depends_on(vals, syms):
            return ca.vertcat(vals, *ext_val)
        vals = ca.substitute([vals], [syms], [vals])[0]
    loop = sorted({str(s) for k, s in enumerate(driven_sym) if ca.depends_on(vals[k], syms)})
    raise ModelError(
        src,
        "block",
        f"algebraic loop: plant inputs {', '.join(loop)} depend on themselves "
        "through continuous blocks with direct feedthrough",
    )


def _aliases(craft: Spacecraft, outputs: list[Output]) -> list[Output]:
    """Stable names for outputs ([[output]] in the description)."""
    by_label = {o.label: o for o in outputs}
    signals = {o.label: o.expr for o in outputs}
    out: list[Output] = []
    for i, (name, ref) in enumerate(craft.aliases):
        if name in by_label or any(a.label == name for a in out):
            raise ModelError(craft.source, f"output[{i}].name", f"{name!r} names an existing output")
        expr = _resolve(craft.source, f"output[{i}].signal", ref, signals)
        of = by_label[Label.parse(ref).name]
        out.append(Output(name, expr, of.unit, f"{ref} ({of.description})"))
    return out


def _listed(labels: tuple[str, ...], most: int = 4) -> str:
    """Up to ``most`` labels, then how many more (a description stays a line)."""
    more = f" and {len(labels) - most} more" if len(labels) > most else ""
    return ", ".join(labels[:most]) + more


def _drive_unit(drives: tuple[str, ...], plant_inputs: dict[str, tuple[ca.SX, str]]) -> str:
    """The unit of a block's output: that of the plant inputs it drives if they share one, else ``""``
    (a bad reference is reported where the drives are wired)."""
    units = set()
    for ref in drives:
        label = _label(ref)
        if label is None or label.name not in plant_inputs:
            return ""
        units.add(plant_inputs[label.name][1])
    return units.pop() if len(units) == 1 else ""


def _alias_rows(craft: Spacecraft, outputs: list[Output]) -> tuple[int, ...]:
    """The rows of the stacked ``outputs`` that the aliases ([[output]], checked by :func:`_aliases`) repeat."""
    offsets, offset = {}, 0
    for o in outputs:
        offsets[o.label] = (offset, int(o.expr.shape[0]))
        offset += int(o.expr.shape[0])
    rows: list[int] = []
    for _, ref in craft.aliases:
        label = Label.parse(ref)
        start, size = offsets[label.name]
        rows += [start + label.index] if label.index is not None else range(start, start + size)
    return tuple(rows)


def _assign(z_vec: ca.SX, z_labels: SignalTable, block: str, value: ca.SX) -> ca.SX:
    """z_vec with the discrete states of ``block`` (contiguous) replaced by ``value``."""
    parts = [e for e in z_labels.entries if e.label.startswith(f"{block}.")]
    lo = min(e.offset for e in parts)
    hi = max(e.offset + e.size for e in parts)
    before, after = list(range(lo)), list(range(hi, z_vec.shape[0]))
    # an empty index list would give a 1x0 slice, which vertcat counts as a row
    return ca.vertcat(*([z_vec[before]] if before else []), value, *([z_vec[after]] if after else []))


def _dependency_order(craft: Spacecraft, src: str) -> list[str]:
    """Block names so that every block comes after the blocks whose outputs it reads."""
    names = {b.name for b in craft.blocks}
    deps = {}
    for b in craft.blocks:
        refs = {label.name.rpartition(".")[0] for r in b.inputs if (label := _label(r))}
        deps[b.name] = refs & names
    order: list[str] = []
    while len(order) < len(deps):
        ready = [k for k in deps if k not in order and deps[k] <= set(order)]
        if not ready:
            loop = sorted(set(deps) - set(order))
            raise ModelError(src, "block", f"algebraic loop between blocks {', '.join(loop)} (insert a digital_delay)")
        order.extend(ready)
    return order
