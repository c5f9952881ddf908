"""The command line: ``python -m pipeline <command>`` and the single-item commands behind it."""
