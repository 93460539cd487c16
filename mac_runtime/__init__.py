"""MAC runtime: the car side. Imports no torch, not even lazily."""

__version__ = "0.1.0"
