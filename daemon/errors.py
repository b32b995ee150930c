"""Errors an operator can act on: printed as one clear line by the CLI, without a traceback."""


class UserError(Exception):
    """Bad input from the operator: a config, a key file, a command-line value."""
