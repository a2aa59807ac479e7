"""The simulator service: ``python -m services.sim`` / ``ferl serve sim``."""
