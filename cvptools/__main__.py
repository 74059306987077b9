"""``python -m cvptools`` runs the command line."""

import sys

from cvptools.cli import main

sys.exit(main())
