"""``python -m sitl``: the ``sitl`` command."""

import sys

from sitl.cli import main

sys.exit(main())
