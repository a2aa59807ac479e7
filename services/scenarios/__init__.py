"""Scripted people playing whole scenarios against the live services (``ferl up --scenario ...``)."""
