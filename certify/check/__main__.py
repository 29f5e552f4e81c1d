"""``python -m certify.check CERT.json``: the independent checker (:mod:`certify.check.cli`)."""

import sys

from certify.check.cli import main

sys.exit(main())
