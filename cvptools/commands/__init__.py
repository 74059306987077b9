"""CLI subcommands; each module defines ``register(subparsers)`` (see :mod:`cvptools.cli`)."""
