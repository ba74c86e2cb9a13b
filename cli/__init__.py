"""brachyprep.cli: the `brachyprep` command (one module per subcommand)."""
