"""The README's UARS tuning study (issue 18): the attitude gains and HALOE's fine-track gain tuned
together, robust over four array drive angles, for HALOE's 2-s RPE under the MLS scan's lines while HALOE
tracks the sun, with a 6 dB / 35 deg disk margin at each wheel and at the fine-track loop over the
attitude band (1 mHz to 3.9 Hz; the orbit-rate momentum mode named as excluded). Run it from the
repository root::

    .venv/bin/python examples/uars_tuning.py [OUT_DIR]

It prints the tuning, the margins before and after (over the band and over the whole band), the jitter
figures, and writes OUT_DIR/uars_tuning.png (default out/): |S|, |T| before and after, the RPE bars.
The study's choices are explained in csisynth.study.tuning.
"""

import sys
import time
from pathlib import Path

import csisynth as cs
from csisynth.report.margin_plots import plot_tuning
from csisynth.study import tuning

ARCSEC_PER_RAD = 206264.806

out = Path(sys.argv[1] if len(sys.argv) > 1 else "out")
out.mkdir(parents=True, exist_ok=True)
plant = cs.generate()
start, cpu = time.perf_counter(), time.process_time()
study = tuning.run(plant)
print(f"study wall = {time.perf_counter() - start:.1f} s, CPU {time.process_time() - cpu:.1f} s")
print(study.tuning.format(plant))
print("whole band, before:")
print(study.whole_band_initial.format())
print("whole band, after:")
print(study.whole_band_tuned.format())
for name, (scan0, scan1, whole0, whole1) in tuning.verify(plant, study).items():
    print(
        f"time domain, {name}: the MLS scan's rpe {scan0 * ARCSEC_PER_RAD:.4g} -> {scan1 * ARCSEC_PER_RAD:.4g} arcsec, "
        f"the whole window's {whole0 * ARCSEC_PER_RAD:.4g} -> {whole1 * ARCSEC_PER_RAD:.4g} arcsec"
    )
figures = tuning.jitter_figures(plant, study)
for name, (before, after) in figures.items():
    print(f"{name:20s} rpe {before * ARCSEC_PER_RAD:.4g} -> {after * ARCSEC_PER_RAD:.4g} arcsec")
plot_tuning(study.tuning.margins_initial, study.tuning.margins_tuned, figures, out / "uars_tuning.png")
print(f"figure = {out / 'uars_tuning.png'}")
