"""``python -m train.online ...``: see `train.online`."""

from train.online.cli import main

if __name__ == "__main__":
    from common import cli as _cli
    from train.dataset import DatasetError

    _cli.run_main(main, "train.online", (FileNotFoundError, DatasetError, ValueError))
