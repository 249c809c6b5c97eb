"""``python -m wvp.cli``: the same as the ``wvp`` console script."""

import sys

from . import main

sys.exit(main())
