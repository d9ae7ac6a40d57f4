"""bacttrack: tracking and swim-mode analysis of two-channel swimming-bacteria recordings."""

__version__ = "0.1.0"
