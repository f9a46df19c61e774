"""slscan: Gray-code structured-light stereo scanning of industrial workpieces."""

__version__ = "0.1.0"
