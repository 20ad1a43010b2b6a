"""pservo: experiment runner for pneumatic position servo-drives under fractional-order control."""

__version__ = "0.1.0"
