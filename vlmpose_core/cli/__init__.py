"""The ``vlmpose`` command line: ``main`` (one subcommand per module in ``commands/``), ``scene_args``
(the --scene / --rgbd / ... arguments every command shares, one per ``SceneSpec`` field), ``fields`` (the
one rule from a field to its flag) and ``values`` (each option's argparse type, from the schema of its
value)."""
