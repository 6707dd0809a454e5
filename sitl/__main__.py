"""``python -m sitl``: same as ``scenefix-sitl``."""

import sys

from sitl.cli import main

sys.exit(main())
