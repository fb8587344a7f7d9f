"""``python -m smoother``: the command line (`smoother.cli`)."""

import sys

from smoother.cli import main

sys.exit(main())
