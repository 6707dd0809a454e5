"""``python -m ground``: same as ``scenefix-ground``."""

import sys

from ground.cli import main

sys.exit(main())
