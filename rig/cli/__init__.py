"""The ``rig`` command line: one module per subcommand."""
