"""The one exception of the checkpoint package: every unusable file is reported with it."""


class CheckpointError(Exception):
    """A checkpoint (or an upstream file being imported) is unusable; the message says why."""
