"""The trace-capture service: ``python -m services.capture`` / ``ferl serve capture``."""
