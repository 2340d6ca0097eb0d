"""Command-line entry points: oasis-serve, oasis-ckpt, oasis-train. Thin: parse, then call the library."""

from __future__ import annotations

import argparse
import sys


# --- oasis-ckpt -------------------------------------------------------------------------------------------


def ckpt_main(argv: list[str] | None = None) -> int:
    raise SystemExit("oasis-ckpt: not yet")


# --- oasis-serve ------------------------------------------------------------------------------------------


def serve_main(argv: list[str] | None = None) -> int:
    raise SystemExit("oasis-serve: not yet")


# --- oasis-train ------------------------------------------------------------------------------------------


def train_main(argv: list[str] | None = None) -> int:
    raise SystemExit("oasis-train: not yet (issue 6)")
