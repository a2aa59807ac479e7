"""The feature-learner service (``ferl serve feature-learner``): traces in, learned features out."""
