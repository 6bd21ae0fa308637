"""The one exception type for problems a user can fix (bad input, bad arguments); the CLI turns it into exit 2."""


class InputError(ValueError):
    """A problem with what the user gave us. The message names the file or argument and the fix."""
