"""The one error type of the file formats: every reader of a capture folder, a material
folder, a rig file or a Ward parameter folder raises it, naming the file and the defect."""
from __future__ import annotations

from pathlib import Path


class FormatError(ValueError):
    """A file of ours is missing or malformed; the message names the file and the defect."""

    def __init__(self, path, problem: str):
        super().__init__(f"{path}: {problem}")
        self.path = Path(path)
        self.problem = problem

    def __reduce__(self):          # picklable as raised: from a worker process to its parent
        return type(self), (self.path, self.problem)
