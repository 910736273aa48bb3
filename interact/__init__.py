"""INTERACT: interactive planning via anchor-conditioned prediction and trust-region refinement."""

__version__ = "0.1.0"
