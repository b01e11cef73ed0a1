"""``python -m detr3d``: the same as the ``detr3d`` console script."""

import sys

from detr3d.cli import main

sys.exit(main())
