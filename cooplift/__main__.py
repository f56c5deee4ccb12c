"""`python -m cooplift ...` is the `cooplift` command (the launcher starts its children this way)."""

from cooplift.app.cli import entry

entry()
