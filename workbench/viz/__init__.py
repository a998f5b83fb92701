"""workbench.viz."""
