"""One error type for every bad input: it names the problem and the fix."""
from __future__ import annotations


class GablError(Exception):
    """A user-facing error. `str(err)` is '<problem>. Fix: <fix>' and is printed without a traceback."""

    def __init__(self, problem: str, fix: str | None = None):
        self.problem = problem
        self.fix = fix
        super().__init__(problem if fix is None else f"{problem}. Fix: {fix}")


class AirwayError(GablError):
    """The airway (mask or mesh) cannot be used."""


class BundleError(GablError):
    """A prior bundle is missing, corrupt, of another version, or mismatched with a model."""


class ModelError(GablError):
    """An ONNX model is missing, corrupt or mismatched."""
