"""The one exception a user sees: a clear, one-line message, never a traceback."""


class SlscanError(Exception):
    """A problem with the user's input or set-up.

    The message names the file (and pose, camera) and what is wrong, so that the
    command line can print it as one line and exit with a non-zero status.
    """
