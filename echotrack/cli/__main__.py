"""``python -m echotrack.cli``: the ``echotrack`` command."""

import sys

from echotrack.cli import main

sys.exit(main())
