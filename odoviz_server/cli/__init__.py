"""The ``odoviz`` command line."""
