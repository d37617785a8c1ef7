"""Emulators of the rig's hardware at its real boundaries, for CI and for trying rtctl
without a rig: a shared library with comedilib's ABI (PCI-1710/1716 driving a simulated
beam) and an optoNCDT 2300 on loopback TCP (its ASCII commands and its measurement stream)
or on a pty (its RS422 output); the two sensors run on one clock (sensor_clock).
"""
