"""workbench.capture."""
