"""gfmav: output group formation tracking flown on real autopilots."""

__all__ = ["__version__"]
__version__ = "0.1.0"
