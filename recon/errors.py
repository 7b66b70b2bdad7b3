"""The project's single user-facing exception type.

Anything a user can fix (bad path, malformed file, unknown option value) raises ``ReconError``
with a one-line message that names the file or value and says what to do. The CLI maps it to
exit status 2 without a traceback (``--debug`` shows one).
"""


class ReconError(Exception):
    """A problem with the user's input or environment, with a one-line fix in its message."""

    exit_code = 2
