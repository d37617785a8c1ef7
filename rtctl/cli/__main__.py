"""``python -m rtctl.cli``: the same as the ``rtctl`` console script."""

import sys

from rtctl.cli.main import main

sys.exit(main())
