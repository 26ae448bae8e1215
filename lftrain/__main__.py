"""``python -m lftrain``: see :mod:`lftrain.cli`."""

import sys

from lftrain.cli import main

sys.exit(main())
