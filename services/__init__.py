"""Long-running Zenoh services around ``ferl`` (each ``python -m services.<name>`` / ``ferl serve <name>``)."""
