"""`python -m symmgrid_mjx.fake_robot ...`: the same as `python -m symmgrid_mjx fake-robot ...`."""

import sys

from symmgrid_mjx.fake_robot.cli import main

sys.exit(main())
