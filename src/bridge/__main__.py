"""``python -m bridge`` runs the ``bridge`` command (e.g. from a checkout on PYTHONPATH, without installing)."""

import sys

from bridge.cli import main

if __name__ == "__main__":
    sys.exit(main())
