"""OASIS serve robot-side client: wire protocol, chunk execution, safety and robot adapters."""

__version__ = "0.1.0"
