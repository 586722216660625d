"""``python -m torchrl_lamo.datasets {generate,train-policy,info,...}``: the command line of
:mod:`torchrl_lamo.data_making.cli`, under the name README and docs use.

An entry point only (nothing imports it), so it may reach the making part above this one.
"""
import sys

from ..data_making.cli import main

if __name__ == "__main__":
    sys.exit(main())
