"""The package version (one definition: ``pyproject.toml`` carries the same string, checked by a test)."""

__version__ = "0.8.0"
