"""``python -m service.cli``: the ``dfvo`` command."""

import sys

from service.cli import main

sys.exit(main())
