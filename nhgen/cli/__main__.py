"""``python -m nhgen.cli``: the ``nhgen`` command."""
import sys

from . import main

sys.exit(main())
