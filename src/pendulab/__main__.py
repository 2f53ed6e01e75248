"""``python -m pendulab``: the command line (:func:`pendulab.cli`)."""

import sys

from pendulab.cli import main

sys.exit(main())
