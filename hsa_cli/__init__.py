"""hsa: calibration and evaluation toolkit for 2x2 HSA platforms."""

__version__ = "0.1.0"
