"""workbench: record, annotate and compare free-path detectors on stereo recordings."""

__version__ = "0.1.0"
