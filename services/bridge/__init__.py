"""The bridge: the teaching page of ``ferl teach`` on a local web server, talking to the services over the bus."""
