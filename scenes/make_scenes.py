"""Regenerate the committed demo stage ``scenes/demo.usda``: ``python scenes/make_scenes.py``.

The scene is defined in :mod:`wvp.demo` (a UsdSkel bend rig and a twisted point cache, both linear-blend
skinned so they lose volume); this script only writes it next to itself.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from wvp.demo import make_demo


def main() -> int:
    out = make_demo(HERE / "demo.usda")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
