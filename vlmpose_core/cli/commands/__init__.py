"""One module per ``vlmpose`` subcommand: ``HELP``, ``add_arguments(parser)``, ``run(args)``."""
