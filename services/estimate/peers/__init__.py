"""Peer filters for comparison (the ``triax[peers]`` extra): one module each, declaring its class
as ``PEER`` (see :mod:`.base`). Every module here but ``base`` is a peer."""
