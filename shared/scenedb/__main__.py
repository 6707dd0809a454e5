"""``python -m shared.scenedb`` = ``scenefix-db``."""

import sys

from shared.scenedb.cli import main

sys.exit(main())
