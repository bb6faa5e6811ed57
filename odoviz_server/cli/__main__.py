"""``python -m odoviz_server.cli`` runs the ``odoviz`` command."""

import sys

from odoviz_server.cli.main import main

sys.exit(main())
