"""The errors the app shows to the user as they are (HTTP 400/404, GUI notifications)."""

from navapp.errors import UserError


class AppError(UserError):
    """A request the app refuses; the message is shown to the user as it is."""


class NotFoundError(AppError):
    """An unknown target id, camera or client."""
