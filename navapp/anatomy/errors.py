"""Named errors of the anatomy stage: one line that says the file or input and what is wrong."""

from __future__ import annotations

from navapp.errors import UserError


class AnatomyError(UserError):
    """A mesh or landmark file that cannot be used (missing, empty, not a mesh, not closed)."""


class RegistrationError(AnatomyError):
    """Registration inputs that cannot give a unique transform (coincident, collinear, too few)."""
