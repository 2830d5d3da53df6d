"""``python -m ppsr_cli``: the same as the ``ppsr`` console script."""

import sys

from ppsr_cli import main

if __name__ == "__main__":
    sys.exit(main())
