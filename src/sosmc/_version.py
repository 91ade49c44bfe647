"""The package version, in a module of its own so that every layer can read it without importing the
package root (the facade in ``sosmc/__init__.py`` imports the layers, not the other way round)."""

__version__ = "0.1.0"
