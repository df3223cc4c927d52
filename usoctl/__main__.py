"""``python -m usoctl``: the ``usoctl`` command."""

import sys

from .cli import main

sys.exit(main())
