"""The harness's one error family.  Every error a user can cause (a bad
scenario, a damaged run directory or flight log, a texture file that is no
image, a baseline that cannot be read, a tune that cannot be met) is a
:class:`HarnessError`: ``line()`` is its one-line message and ``exit_code``
the command line's exit status.  The CLI catches this class in one place."""


class HarnessError(Exception):
    """A user-facing error: ``str(e)`` (or ``line()``) is one line naming the file, key and what is allowed."""
    exit_code = 2

    def line(self) -> str:
        return str(self)


class ScenarioError(HarnessError):
    """Bad scenario input (a file, a key, a --set, a flag's value)."""


class TextureError(HarnessError):
    """A floor texture that cannot be made (an unreadable image file)."""

    def line(self) -> str:
        return f"floor.texture: {self}"


class RunDirError(HarnessError):
    """A run directory that cannot be used, read or written."""


class LogError(HarnessError):
    """A flight log that cannot be read (missing topic, bad CRC, truncated, NaN ...)."""


class ReportError(HarnessError):
    """The summary or report of a finished sweep could not be written."""


class BaselineError(HarnessError):
    """The regression gate's baseline file is missing, damaged or of another scenario."""


class TuneError(HarnessError):
    """`harness tune` cannot produce gains (margins that cannot be met, a fit that explains nothing ...)."""

    def line(self) -> str:
        return f"{self} (no gains file written)"
