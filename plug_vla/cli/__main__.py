"""``python -m plug_vla.cli``: the ``plug-vla`` command (the tests run it this way)."""

import sys

from plug_vla.cli.main import main

sys.exit(main())
