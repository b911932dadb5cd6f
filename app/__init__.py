"""rnav: reactive, map-free collision avoidance for PX4 quadrotors with one RGB-D camera."""

__version__ = "0.1.0"
