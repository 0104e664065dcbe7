"""`python -m services.dashboard` (how `dcmg up --dashboard` starts it)."""

import sys

from .server import main

sys.exit(main())
