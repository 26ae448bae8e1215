"""``python -m lfsim``: see :mod:`lfsim.cli`."""

import sys

from lfsim.cli import main

sys.exit(main())
