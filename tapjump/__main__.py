"""``python -m tapjump``: the same as the ``tapjump`` command."""

import sys

from tapjump.cli import main

sys.exit(main())
