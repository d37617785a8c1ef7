"""rtctl's built-in hardware-boundary backends: the simulated plant (``sim``) and the rig
(``rig``: PCI-1710/1716 through comedilib, amplifier, optoNCDT 2300).

They implement the core's driver contract (rtctl.driver) and reach it through the
``rtctl.drivers`` entry points in pyproject.toml, like any third-party backend: the core
imports nothing from here.
"""
