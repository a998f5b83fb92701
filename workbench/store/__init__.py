"""workbench.store."""
