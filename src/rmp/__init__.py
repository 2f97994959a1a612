"""Random-mask pretraining for motion prediction."""

__version__ = "0.1.0"
