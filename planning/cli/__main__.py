"""``python -m planning.cli``: the ``usnav`` command."""

import sys

from planning.cli import main

sys.exit(main())
