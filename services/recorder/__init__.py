"""The session recorder service (``ferl serve recorder``)."""
