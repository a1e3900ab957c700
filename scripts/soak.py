"""Soak benchmark (the logic is in :mod:`dagcraft.soak`; ``dagcraft bench soak`` is the same).

python scripts/soak.py --minutes 3 [--config configs/hrl_oracle.yaml] [--json out.json]
"""

from __future__ import annotations

import sys

from dagcraft.soak import main

if __name__ == "__main__":
    sys.exit(main())
