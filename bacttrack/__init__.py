"""bacttrack: tracking and swim-mode analysis of two-channel swimming-bacteria recordings."""

__version__ = "0.2.0.dev25"
