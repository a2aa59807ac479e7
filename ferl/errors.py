"""The root of ferl's errors: every error the library and the services raise on bad input or a
failed operation derives from :class:`FerlError` (and keeps its usual base, e.g. ``ValueError``)."""

from __future__ import annotations


class FerlError(Exception):
    """A ferl error. ``field`` names the field or option at fault (None when it is not about one),
    ``problem`` says what is wrong with it; the message is ``"<field>: <problem>"``."""

    field: str | None = None

    def __init__(self, problem: str = "", *args: object, field: str | None = None):
        self.problem = problem
        if field is not None:
            self.field = field
        super().__init__(f"{field}: {problem}" if field else problem, *args)
