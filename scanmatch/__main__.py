"""``python -m scanmatch ...``: the same as the ``scanmatch`` command."""

from .cli import run

run()
