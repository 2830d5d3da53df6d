"""``python -m ppsr_core.cli``: the same as the ``ppsr`` console script."""

import sys

from ppsr_core.cli import main

if __name__ == "__main__":
    sys.exit(main())
