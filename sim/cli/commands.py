"""What every ``csi`` subcommand shares: help, an example, --quiet."""

from __future__ import annotations

import argparse


def add_command(subparsers, name: str, func, help: str, example: str, description: str | None = None):
    """A subparser with its help, a description, an ``example:`` epilog and ``--quiet``."""
    p = subparsers.add_parser(
        name,
        help=help,
        description=description or help,
        epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.set_defaults(func=func)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p
