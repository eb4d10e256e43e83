"""The one base class of the errors a user can fix.

A ``UserError`` is a mistake in a file, a field, an argument or a request that the user can
put right, and its message names the file (and field) or the request at fault, so every
front end shows it as it is, in one place each: ``navapp.cli.main`` prints one ``error:``
line and exits with status 2, the web API's error middleware
(``server/web/middleware.py``) answers 400 with ``{"error": ...}``, the Unity stream
replies with an error line. Any other exception is a bug and keeps its traceback (a 500
in the web API).

Each module keeps its own subclass (``RigError``, ``RecordingError``, ...), so a caller can
still catch one kind; the front ends catch ``UserError``. It is a ``ValueError``, as each of
them was before there was a common base.
"""


class UserError(ValueError):
    """A mistake the user can fix; the message names the file, field or request at fault."""
