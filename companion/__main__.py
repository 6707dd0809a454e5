"""``python -m companion``: same as ``scenefix-companion``."""

import sys

from companion.cli import main

sys.exit(main())
