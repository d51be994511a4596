"""The DBC files (a package only so that setuptools ships them as package data)."""
