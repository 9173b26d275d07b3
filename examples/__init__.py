"""Example modules for users of the library (not imported by the library itself)."""
