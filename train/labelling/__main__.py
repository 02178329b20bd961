"""``python -m train.labelling --dataset=...`` (or ``... export``): see server.py."""

import sys

from train.labelling.server import main

sys.exit(main())
