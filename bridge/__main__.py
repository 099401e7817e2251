"""``python -m bridge`` is the ``mavatt`` command."""

import sys

from bridge.cli import main

sys.exit(main())
