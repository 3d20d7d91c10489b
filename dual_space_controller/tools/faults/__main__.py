"""``python -m dual_space_controller.tools.faults``: the suite's command line (and its rogue and stranger processes)."""

import sys

from dual_space_controller.tools.faults.suite import main

sys.exit(main())
