"""``python -m softjax.meshing arm ...`` (see :func:`softjax.meshing.main`)."""

import sys

from ._cli import main

sys.exit(main())
