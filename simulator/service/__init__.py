"""The simulator service: the physical world of the stack (``python -m simulator.service``)."""
