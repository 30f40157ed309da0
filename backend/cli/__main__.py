"""``python -m backend.cli``: the ``csr`` command line."""

import sys

from backend.cli import main

sys.exit(main())
