"""Bring-up subcommands of the rigd CLI: ``rigd devices`` and ``rigd rail``."""
