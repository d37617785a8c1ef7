"""Hardware-boundary backends for rtctl (simulated plant, PCI-1710/1716 + optoNCDT rig).

The driver contract and its backends arrive with the real-time engine; the physics core
(``rtctl.kernels``) is written so that they can call it unchanged.
"""
