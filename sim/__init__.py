"""Simulation runtime: integration driver and result storage."""
