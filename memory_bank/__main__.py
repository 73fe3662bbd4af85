"""``python -m memory_bank``: see :mod:`memory_bank.cli`."""

import sys

from memory_bank.cli import main

sys.exit(main())
