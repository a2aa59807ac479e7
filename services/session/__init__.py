"""Session tools: ``ferl session ls|info|play|export|view|recover``."""
