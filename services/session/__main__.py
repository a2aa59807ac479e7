"""``python -m services.session ls|info|play|export|view|recover`` (the same as ``ferl session ...``)."""

import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
