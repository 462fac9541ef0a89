"""``python -m nccflow`` (and ``torchrun -m nccflow``) runs the command line."""

import sys

from .cli.main import main

sys.exit(main())
