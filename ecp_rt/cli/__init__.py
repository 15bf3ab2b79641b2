"""The command lines: ``ecp-rt`` and its subcommands, argument types, output helpers."""
