"""The ``rtctl`` command line (console script ``rtctl``, or ``python -m rtctl.cli``).

``main`` (rtctl.cli.main) builds the parser from each command module's ``add_parsers`` and
imports only the module of the command chosen: the commands that talk to a daemon load
neither numpy nor numba. Modules: main (parser, dispatch, errors to exit codes), common
(shared options), offline (model, sim, run, config-schema, probe), service (serve and the
daemon's commands), telemetry and monitor (monitor, record, plot), identify, margins,
report (text output).
"""

from rtctl.cli.main import main

__all__ = ["main"]
