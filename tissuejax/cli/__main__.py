"""``python -m tissuejax.cli``: the ``tissuejax`` command."""

from . import entry

entry()
