"""Model synthesis: the mechanics and every controller block combined into one System.

The System has continuous states x, discrete states z (block states and held block
outputs), external inputs u, parameters p and outputs y, each labelled
``subassembly.signal``. Plant inputs driven by a block are replaced by the block's held
output; the remaining plant inputs stay external inputs.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import casadi as ca

from . import controllers, eom
from .errors import ModelError
from .spec import Spacecraft
from .symbols import SymbolTable

_REF = re.compile(r"([A-Za-z][A-Za-z0-9_]*(?:\.[A-Za-z][A-Za-z0-9_]*)*)(?:\[(\d+)\])?\Z")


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
    outputs: list[tuple[str, ca.SX, str]]
    z_next: ca.SX
    tick: ca.SX
    mass_matrix: ca.SX
    blocks: list[dict] = field(default_factory=list)
    drivers: list[dict] = field(default_factory=list)
    base_tick: float = 0.128

    @property
    def y(self) -> ca.SX:
        return ca.vertcat(*[e for _, e, _ in self.outputs])

    def output_table(self) -> list[dict]:
        out, offset = [], 0
        for label, expr, unit in self.outputs:
            out.append({"label": label, "offset": offset, "size": int(expr.shape[0]), "unit": unit})
            offset += int(expr.shape[0])
        return out

    def args(self):
        return [self.t, self.x.vector, self.z.vector, self.u.vector, self.p.vector]


def _resolve(source: str, key: str, ref: str, signals: dict[str, ca.SX]) -> ca.SX:
    m = _REF.match(ref)
    if not m or m.group(1) not in signals:
        close = [s for s in signals if ref.split("[")[0].split(".")[0] in s][:5]
        hint = f" (known: {', '.join(close)})" if close else ""
        raise ModelError(source, key, f"unknown signal {ref!r}{hint}")
    sig = signals[m.group(1)]
    if m.group(2) is None:
        return sig
    i = int(m.group(2))
    if i >= sig.shape[0]:
        raise ModelError(source, key, f"{ref!r}: index {i} out of range (size {sig.shape[0]})")
    return sig[i]


def synthesise(craft: Spacecraft) -> System:
    """Build the System of a spacecraft: mechanics, blocks, wiring, outputs."""
    t = ca.SX.sym("t")
    x, z, u, p = (SymbolTable(k) for k in ("state", "discrete state", "input", "parameter"))
    mech = eom.build(craft, t, x, u, p)
    src = craft.source

    # blocks, declared in dependency order so that each knows the width of its inputs
    plant_out = {label: expr for label, expr, _ in mech.outputs}
    index = {blk.name: i for i, blk in enumerate(craft.blocks)}
    models: dict[str, controllers.BlockModel] = {}
    for name in _dependency_order(craft, src):
        i, blk = index[name], craft.blocks[index[name]]
        signals = {**plant_out, **{f"{k}.output": m.output for k, m in models.items()}}
        n_in = sum(int(_resolve(src, f"block[{i}].inputs", r, signals).shape[0]) for r in blk.inputs)
        models[name] = controllers.make_block(blk, n_in, z, p)

    # plant inputs driven by blocks are replaced by the blocks' held outputs
    replace_sym, replace_val = [], []
    driven: set[str] = set()
    plant_in = {label: sym for label, (sym, _) in mech.plant_inputs.items()}
    for i, blk in enumerate(craft.blocks):
        targets = [(r, _resolve(src, f"block[{i}].drives", r, plant_in)) for r in blk.drives]
        width = sum(int(s.shape[0]) for _, s in targets)
        out = models[blk.name].output
        if targets and width != out.shape[0]:
            raise ModelError(src, f"block[{i}].drives", f"{width} plant inputs driven by {out.shape[0]} block outputs")
        k = 0
        for ref, sym in targets:
            if ref in driven:
                raise ModelError(src, f"block[{i}].drives", f"plant input {ref!r} is driven twice")
            driven.add(ref)
            for j in range(sym.shape[0]):
                replace_sym.append(sym[j])
                replace_val.append(out[k])
                k += 1
    u_ext = SymbolTable("input")
    for sig, sym in zip(u.signals, u.symbols):
        scalars = [sig.label] if sig.size == 1 else [f"{sig.label}[{j}]" for j in range(sig.size)]
        if sig.label in driven or all(s in driven for s in scalars):
            continue
        # a partly driven input stays external; its driven components ignore the external value
        new = u_ext.add(sig.label, sig.size, sig.unit)
        for j in range(sig.size):
            if scalars[j] not in driven:
                replace_sym.append(sym[j])
                replace_val.append(new[j])

    def wire(expr):
        return ca.substitute([expr], [ca.vertcat(*replace_sym)], [ca.vertcat(*replace_val)])[0] if replace_sym else expr

    xdot = wire(mech.xdot)
    outputs = [(label, wire(e), unit) for label, e, unit in mech.outputs]
    for blk_name, bm in models.items():
        outputs.append((f"{blk_name}.output", bm.output, ""))
    mass_matrix = wire(mech.mass_matrix)

    # discrete update in dependency order, each block gated by its sampling instants
    tick = ca.SX.sym("tick")
    y_fn = ca.Function("y", [t, x.vector, z.vector, u_ext.vector, p.vector],
                       [ca.vertcat(*[e for _, e, _ in outputs])])
    offsets, off = {}, 0
    for label, e, _ in outputs:
        offsets[label] = (off, int(e.shape[0]))
        off += int(e.shape[0])
    z_cur = z.vector
    z_labels = z.describe()
    for name, bm in models.items():
        y_now = y_fn(t, x.vector, z_cur, u_ext.vector, p.vector)
        signals = {label: y_now[o:o + n] for label, (o, n) in offsets.items()}
        inp = ca.vertcat(*[_resolve(src, f"block[{index[name]}].inputs", r, signals) for r in bm.block.inputs])
        s_next, y_next = bm.step(inp)
        fire = ca.fmod(tick, round(bm.block.period / craft.base_tick)) == 0
        gated = ca.if_else(fire, ca.vertcat(s_next, y_next), ca.vertcat(bm.state, bm.output))
        z_cur = _assign(z_cur, z_labels, name, gated)
    blocks = [{"name": b.name, "kind": b.kind, "period": b.period, "ticks": round(b.period / craft.base_tick)}
              for b in craft.blocks]
    drivers = [{"label": lab, "kind": d.kind, "times": list(d.times), "step_time": d.step_time,
                "period": d.period, "t0": d.t0} for lab, d in mech.breakpoints]
    return System(craft.name, t, x, z, u_ext, p, xdot, outputs, z_cur, tick, mass_matrix, blocks, drivers,
                  craft.base_tick)


def _assign(z_vec: ca.SX, z_labels: list[dict], block: str, value: ca.SX) -> ca.SX:
    """z_vec with the state and output entries of ``block`` replaced by ``value``."""
    parts = [e for e in z_labels if e["label"] in (f"{block}.state", f"{block}.output")]
    lo = min(e["offset"] for e in parts)
    hi = max(e["offset"] + e["size"] for e in parts)
    before, after = list(range(lo)), list(range(hi, z_vec.shape[0]))
    # an empty index list would give a 1x0 slice, which vertcat counts as a row
    return ca.vertcat(*([z_vec[before]] if before else []), value, *([z_vec[after]] if after else []))


def _dependency_order(craft: Spacecraft, src: str) -> list[str]:
    """Block names so that every block comes after the blocks whose outputs it reads."""
    names = {b.name for b in craft.blocks}
    deps = {}
    for b in craft.blocks:
        refs = {r.split("[")[0] for r in b.inputs}
        deps[b.name] = {r.removesuffix(".output") for r in refs if r.endswith(".output") and r.removesuffix(".output") in names}
    order: list[str] = []
    while len(order) < len(deps):
        ready = [k for k in deps if k not in order and deps[k] <= set(order)]
        if not ready:
            loop = sorted(set(deps) - set(order))
            raise ModelError(src, "block", f"algebraic loop between blocks {', '.join(loop)} (insert a digital_delay)")
        order.extend(ready)
    return order
