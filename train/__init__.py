"""Command-line entry point for training (``python -m train --help``)."""
