"""STVO: visual odometry with consistent spatio-temporal correspondence (AAAI-25)."""
__version__ = "0.1.0"
