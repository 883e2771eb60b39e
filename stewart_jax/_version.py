"""The package version, in one place (read by hatch for the wheel, and by the reports)."""

__version__ = "0.12.11"
