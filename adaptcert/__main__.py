"""python -m adaptcert: the ``adaptcert`` command (see :mod:`adaptcert.cli`)."""

import sys

from adaptcert.cli import main

sys.exit(main())
