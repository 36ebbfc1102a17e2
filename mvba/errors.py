"""Domain exceptions. The CLI maps every `MvbaError` to one line on stderr and exit code 1.

Messages follow one pattern: what was expected, what was found, what to do.
"""


class MvbaError(Exception):
    """Base of every error mvba raises on purpose (bad input, failed stage)."""


class ConfigError(MvbaError):
    """A configuration or rig file is malformed: unknown key, wrong type or length, bad value."""


class InputError(MvbaError):
    """Input data is missing, unreadable or inconsistent (images, folders, tracks files)."""


class EstimationError(MvbaError):
    """An estimation step could not produce a trustworthy result (too few inliers, degenerate)."""


class OutputError(MvbaError):
    """An output could not be written (folder not writable, exists without --overwrite)."""


class DiskFullError(OutputError):
    """An output could not be written because the file system is full (ENOSPC / EDQUOT).

    `path` is the output being written (for a file inside an `atomic_dir`, its final path).
    """

    def __init__(self, path) -> None:
        self.path = path
        super().__init__(f"disk full while writing {path}: free space and re-run")
