"""Every ``rigd`` subcommand, one module each (``add_parser(subparsers)`` + ``run(args)``), listed
in :data:`rig.app.cli.COMMANDS`; shared flags in :mod:`rig.app.commands.args`."""
