"""The package version (the ground floor: every stage may import it)."""
__version__ = "0.1.0"
