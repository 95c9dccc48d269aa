"""``python -m failsafe``: the ``failsafe`` command."""

import sys

from failsafe.tools.cli import main

sys.exit(main())
