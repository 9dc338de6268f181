"""``python -m softjax.cli ...``: the ``softjax`` command."""

import sys

from . import main

sys.exit(main())
