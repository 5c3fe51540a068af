"""The ``lorna-geo`` command line. Nothing in the library imports this package."""
