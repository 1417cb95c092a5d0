"""``python -m studies`` runs the ``necrotherm`` command line."""

import sys

from studies.cli import main

sys.exit(main())
