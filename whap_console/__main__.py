"""``python -m whap_console`` = the ``whap-console`` command (:func:`whap_console.cli.main`)."""

import sys

from whap_console.cli import main

sys.exit(main())
