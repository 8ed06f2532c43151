"""``python -m automerge_core.cli``: the offline subcommands without ROS."""

import sys

from automerge_core.cli import main

sys.exit(main())
