from __future__ import annotations

import sys

from .entry import run

sys.exit(run())
