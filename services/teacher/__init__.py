"""The scripted teacher: teaches features by teleoperating the simulated arm (``ferl serve teacher``, ``ferl up``)."""
