"""SRT calibration station: everything that is not the web app."""

__version__ = "0.1.0"
