"""``python -m wvp.bench.thesis``: the same as ``wvp bench thesis``."""

import sys

from . import main

sys.exit(main())
