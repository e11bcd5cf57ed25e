"""``python -m plenodepth`` (also what ``torchrun -m plenodepth`` runs)."""

import sys

from .cli import main

sys.exit(main())
