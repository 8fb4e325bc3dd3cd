"""`python -m pmtorch ...` (and `torchrun -m pmtorch train ...`)."""

import sys

from pmtorch.cli import main

sys.exit(main())
