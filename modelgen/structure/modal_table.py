"""The modal table printed by ``csi modes``."""

from __future__ import annotations

import numpy as np

from csisynth.modelgen.description.spec import FlexibleBody
from csisynth.modelgen.structure.fe import effective_mass_fractions


def _vector(v) -> str:
    return "[" + ", ".join(f"{x + 0.0:.7g}" for x in np.ravel(v)) + "]"  # + 0.0: no "-0"


def format_modes(bodies: tuple[FlexibleBody, ...]) -> str:
    """Per flexible body: where each ingredient came from and the checks it passed, the units, the
    rigid mass properties about the attachment, then per mode the frequency (Hz, 7 significant
    digits, as an f06 prints them), damping and effective mass and inertia fractions."""
    lines = []
    header = (
        f"{'mode':>4} {'freq Hz':>14} {'damping':>8} {'mass x':>7} {'mass y':>7} {'mass z':>7} "
        f"{'inert x':>7} {'inert y':>7} {'inert z':>7}"
    )
    for fb in bodies:
        md = fb.modal
        trans, rot = effective_mass_fractions(md)
        lines.append(f"{fb.name}: {md.n_modes} modes, mass {md.mass:.7g} kg ({fb.source or 'from Python'})")
        lines.append(f"  units: {md.units_note}")
        lines += [f"  {line}" for line in md.sources]
        lines.append(
            f"  rigid mass properties about the attachment: first moment {_vector(md.first_moment)} kg m, "
            f"inertia {_vector(md.inertia)} kg m^2"
        )
        lines.append(
            "  residual flexibility: "
            + ("at the nodes" if md.node_residual_flexibility is not None else "none (no stiffness matrix)")
        )
        lines.append(header)
        for k in range(md.n_modes):
            lines.append(
                f"{k + 1:>4} {md.frequency[k]:>#14.7g} {md.damping[k]:8.4f} "
                + " ".join(f"{v:7.3f}" for v in (*trans[k], *rot[k]))
            )
        lines.append(f"{'sum':>4} {'':>14} {'':>8} " + " ".join(f"{v:7.3f}" for v in (*trans.sum(0), *rot.sum(0))))
        lines.append("")
    return "\n".join(lines)
