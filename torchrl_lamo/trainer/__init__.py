"""Training runs: the run folder, the loop's bookkeeping, scoring and plots, config and CLI,
logging. ``trainer.config`` imports nothing heavy (the examples' ``--help`` reads it first)."""
