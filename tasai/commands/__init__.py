"""One module per ``tasai`` subcommand, each with ``register(subparsers)``."""
