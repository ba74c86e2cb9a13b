"""``python -m brachyprep.cli ...``: the ``brachyprep`` command, for where its script is not on PATH."""

from brachyprep.cli.main import entry

entry()
