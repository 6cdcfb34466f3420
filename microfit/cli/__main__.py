"""``python -m microfit.cli``: the ``microfit`` command."""

import sys

from . import main

sys.exit(main())
