"""Placeholder sub-commands for stages not built yet: one line, non-zero exit."""

from __future__ import annotations

import argparse

from rigs.errors import NotBuiltError


def not_built(stage: str):
    def run(args: argparse.Namespace) -> int:
        raise NotBuiltError(f"'{stage}' is not built yet in this version of unlight")

    return run
