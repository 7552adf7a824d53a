"""``python -m hevbook``: the same as the ``hevbook`` command."""

import sys

from .cli import main

sys.exit(main())
