"""The ``vlmpose`` command line: ``main`` (one subcommand per module in ``commands/``) and
``scene_args`` (the --scene / --rgbd / --up / --front / --split arguments every command shares)."""
