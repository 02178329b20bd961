"""``python -m train.labelling --dataset=...`` (or ``... export``): see cli.py."""

import sys

from train.labelling.cli import main

sys.exit(main())
