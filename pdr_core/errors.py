"""The one documented error type for bad input, and the exit codes of the commands.

Every problem with something the user gave (a file, a folder, an option, a model) raises
:class:`InputError`, whose message names the file and the problem on one line. The commands turn it
into that line on stderr and exit code :data:`EXIT_BAD_INPUT`; anything else is an internal error
(:data:`EXIT_INTERNAL`).
"""

from __future__ import annotations

import os

EXIT_OK = 0
EXIT_INTERNAL = 1
EXIT_BAD_INPUT = 2


class InputError(ValueError):
    """Bad input: a file, folder, option or model that cannot be used as given.

    Parameters
    ----------
    path : path-like or None
        The file or folder at fault (``None`` when no file is involved, e.g. a bad option).
    problem : str
        What is wrong, in a few words, on one line.
    """

    def __init__(self, path: "os.PathLike[str] | str | None", problem: str):
        self.path = None if path is None else os.fspath(path)
        self.problem = " ".join(str(problem).split())
        super().__init__(self.problem if self.path is None else f"{self.path}: {self.problem}")

    def __reduce__(self):
        # picklable with its two arguments (a cluster's worker sends it back to the command)
        return (type(self), (self.path, self.problem))
