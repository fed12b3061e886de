"""``python -m granular_jax.cli ...``: the same as the ``granular-jax`` command."""

import sys

from . import main

sys.exit(main())
