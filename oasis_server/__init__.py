"""OASIS serve: the GPU-side inference server for the OASIS visuomotor policy."""

__version__ = "0.1.0"
