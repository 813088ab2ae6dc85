"""The modal table printed by ``csi modes``."""

from __future__ import annotations

from csisynth.modelgen.description.spec import FlexibleBody
from csisynth.modelgen.structure.fe import effective_mass_fractions


def format_modes(bodies: tuple[FlexibleBody, ...]) -> str:
    """Per flexible body: mode, frequency (Hz), damping, effective mass and inertia fractions."""
    lines = []
    header = (
        f"{'mode':>4} {'freq Hz':>9} {'damping':>8} {'mass x':>7} {'mass y':>7} {'mass z':>7} "
        f"{'inert x':>7} {'inert y':>7} {'inert z':>7}"
    )
    for fb in bodies:
        md = fb.modal
        trans, rot = effective_mass_fractions(md)
        lines += [f"{fb.name}: {md.n_modes} modes, mass {md.mass:.1f} kg ({fb.source or 'from Python'})", header]
        for k in range(md.n_modes):
            lines.append(
                f"{k + 1:>4} {md.frequency[k]:9.4f} {md.damping[k]:8.4f} "
                + " ".join(f"{v:7.3f}" for v in (*trans[k], *rot[k]))
            )
        lines.append(f"{'sum':>4} {'':>9} {'':>8} " + " ".join(f"{v:7.3f}" for v in (*trans.sum(0), *rot.sum(0))))
        lines.append("")
    return "\n".join(lines)
