"""A small end-to-end study of the embedded UARS with the csisynth Python API.

Compile the model, simulate 20 s of the MLS scan, take the Bode plot of one channel of the
linearised plant, one ECSS jitter metric of the run, and the parameters that HALOE's line-of-sight
jitter is most sensitive to. Run it from the repository root::

    .venv/bin/python examples/uars_study.py

It prints one ``name = value unit`` line per figure (tests/test_api.py reads them back).
"""

import numpy as np

import csisynth as cs

ARCSEC_PER_RAD = 206264.806

plant = cs.generate()  # the embedded UARS into generated/ (no work when up to date)
run = cs.simulate(plant, "mls-scan", duration=20.0)
print(f"samples = {run.time.size}")
print(f"final_time = {run.time[-1]:.6g} s")

# the roll axis of the linearised plant, below the first flexible mode: a free rigid body
fr = cs.frequency_response(plant, "bus.torque[0]", "bus.attitude[0]", fmin=0.01, fmax=1.0, n=200)
print(f"bode_magnitude_at_0.01Hz = {fr.magnitude[0]:.6e} rad/(N m)")
print(f"bode_peak_frequency = {fr.frequency[np.argmax(fr.magnitude * fr.omega**2)]:.6g} Hz")

# the roll's relative pointing error over 2-s windows (ECSS RPE), in arcsec
report = cs.jitter(run, "bus.attitude[0]", window=2.0)["bus.attitude[0]"]
print(f"roll_rpe_rms = {report.rpe_rms * ARCSEC_PER_RAD:.6e} arcsec")

# which structural parameters drive HALOE's jitter under the MLS drive disturbance
sens = cs.sensitivity(
    plant,
    input="mls_disturbance.torque[0]",
    output="haloe.los_angle[0]",
    metric="rpe",
    parameters=["im.damping[0]", "im.frequency[0]"],
)
print(f"haloe_rpe_rms = {sens.value * ARCSEC_PER_RAD:.6e} arcsec")
for label, elasticity, _ in sens.ranked():
    print(f"elasticity[{label}] = {elasticity:.6g} 1")
