"""``python -m jaxmdrl ...`` = the ``jaxmdrl`` command (for environments without the script)."""

import sys

from jaxmdrl.cli import main

sys.exit(main())
