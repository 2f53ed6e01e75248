"""``python -m pendulab``: the command line (:func:`pendulab.cli.main`)."""

import sys

from pendulab.cli import main

__all__: list[str] = []

if __name__ == "__main__":
    sys.exit(main())
