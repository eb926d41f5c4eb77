"""``python -m npts_roll.cli VERB ...``, the same as ``npts-roll VERB ...``."""

import sys

from .main import main

sys.exit(main())
