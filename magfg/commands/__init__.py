"""One module per ``magfg`` subcommand, each with ``configure(parser)`` and ``run(args) -> int``.

``arguments`` holds the checks they share (number types, output paths, options that apply
to one choice only); it is not a command.
"""
