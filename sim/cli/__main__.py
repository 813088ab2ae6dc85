"""``python -m csisynth.cli``: the ``csi`` command."""

import sys

from csisynth.cli.main import main

sys.exit(main())
