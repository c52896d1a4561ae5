"""``python -m pam_control.cli``: the ``pam-control`` command."""

import sys

from pam_control.cli import main

sys.exit(main())
