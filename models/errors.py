"""The project's exception root. Every error a user can cause derives from `SafecoopError`."""


class SafecoopError(Exception):
    """Root of safecoop's errors; the CLI prints them as one line and exits non-zero."""

    exit_code = 1


class InputError(SafecoopError):
    """Bad user input (file, field, value, what is allowed). CLI exit code 2."""

    exit_code = 2

    def __init__(self, source: str, field: str | None, message: str):
        self.source, self.field = source, field
        where = f"{source}: {field}" if field else source
        super().__init__(f"{where}: {message}")
