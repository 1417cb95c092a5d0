"""Subcommands of the ``necrotherm`` command line, one module each."""
