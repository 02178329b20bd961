"""``python -m train.reward --dataset=datasets/NAME --out=...``: see `train.reward.cli`."""

from train.reward.cli import main

if __name__ == "__main__":
    from common import cli as _cli

    _cli.run_main(main, "train.reward", (FileNotFoundError,))
