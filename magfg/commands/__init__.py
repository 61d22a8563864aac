"""One module per ``magfg`` subcommand, each with ``configure(parser)`` and ``run(args) -> int``."""
