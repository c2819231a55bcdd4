"""Sub-commands of the ``blinr`` CLI, one module each (see :mod:`blinr.cli`)."""
