"""The driver contract, owned by the core: ``Driver`` (rtctl.driver.base) and the registry
of backends by name (rtctl.driver.registry).

Backends live outside the core (the ``drivers`` package holds the built-in ``sim`` and
``rig``; any installed package can add one) and reach it through the ``rtctl.drivers``
entry-point group. No core module names a backend: the configuration's ``[driver.<name>]``
tables are validated by the record type each backend declares (``Driver.config_type``).
docs/drivers.md says how to write one, and tests/test_driver_contract.py is its acceptance
test.
"""
