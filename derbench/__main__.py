"""``python -m derbench``: the ``derbench`` command."""

import sys

from derbench.cli import main

if __name__ == "__main__":
    sys.exit(main())
