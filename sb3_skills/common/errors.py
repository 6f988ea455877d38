"""Errors that the command-line scripts report as one sentence instead of a traceback."""


class UserError(ValueError):
    """A problem with the user's input (a flag, a file, a dataset), reported as one sentence.

    The scripts catch it and print ``error: <message>`` to stderr with exit code 2. It subclasses
    ``ValueError`` so library callers that already handle bad values keep working.
    """
