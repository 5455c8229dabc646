"""`python -m symmgrid_mjx ...`: see symmgrid_mjx.cli."""

import sys

from symmgrid_mjx.cli import main

sys.exit(main())
