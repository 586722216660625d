"""``python -m torchrl_lamo.data_making``: the same command line as ``python -m torchrl_lamo.datasets``."""
import sys

from .cli import main

if __name__ == "__main__":
    sys.exit(main())
