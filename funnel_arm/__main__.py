"""``python -m funnel_arm``: the same as the ``funnel-arm`` command."""

import sys

from funnel_arm.cli import main

sys.exit(main())
