"""Exports of a run folder to other tools' formats (``blinr export ...``)."""
