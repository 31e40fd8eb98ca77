"""``python -m tentacle_cli``: the same as the ``tentacle`` console script."""

import sys

from .main import main

sys.exit(main())
