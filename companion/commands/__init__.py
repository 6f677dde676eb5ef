"""Subcommands of the `companion` console script (see companion.cli)."""
