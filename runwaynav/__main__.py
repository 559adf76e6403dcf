"""``python -m runwaynav ...``: the same as the ``runwaynav`` console script."""
import sys

from runwaynav.cli import main

sys.exit(main(sys.argv[1:]))
