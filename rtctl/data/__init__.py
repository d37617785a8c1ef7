"""Recorded data: telemetry to .npz/.h5 (record) and the paper-style figures (plot)."""
