"""The examples' configuration: one base dataclass of the fields every offline trainer shares,
parsed by ``transformers.HfArgumentParser`` (every field a ``--flag`` whose help is the
field's ``metadata["help"]``; ``Literal`` fields get ``choices``), with presets and saved
configs layered in one order:

    dataclass defaults < --preset < --config FILE.yaml < explicit flags

``--help`` shows the defaults that apply (the chosen or default preset's), and answers in about
a second: nothing here imports torch. ``--resume DIR`` takes the run's saved config and lets
only session options change. ``--print-config`` prints the checked config as one JSON object
and exits 0 before any work (the sweep compares it with a cell's record, ``sweep/records.py``).
:meth:`BaseConfig.validate` checks every range and combination before any data, model or env
is built; :func:`cli` turns a :class:`UsageError` into one line on stderr and exit code 2
(``--debug`` shows the traceback).

One job per module, lowest first: ``values`` (a field's value as its type, the flag that names
it), ``memory`` (the up-front memory check), ``base`` (:class:`BaseConfig` and its checks),
``saved`` (a run's config on disk, the session fields), ``presets`` (the layers under the
flags), ``parsing`` (:func:`parse_config`, ``--resume``, ``--print-config``), ``entry``
(:func:`cli`: errors to exit codes). Every public name is imported from here.
"""

from ..._utils.errors import TrainingDiverged, UsageError, UserError
from .base import BaseConfig
from .entry import TrainingInterrupted, cli
from .parsing import PRINT_CONFIG, parse_config
from .presets import paper_backbone, paper_task_row
from .saved import NOT_SAVED, SESSION_FIELDS, config_to_yaml, load_config_file

__all__ = ["UsageError", "UserError", "TrainingDiverged", "BaseConfig", "paper_backbone", "paper_task_row",
           "parse_config", "cli", "config_to_yaml", "load_config_file", "TrainingInterrupted", "SESSION_FIELDS",
           "NOT_SAVED", "PRINT_CONFIG"]
