"""Small helpers every part of the package shares; this folder imports nothing else from it."""
