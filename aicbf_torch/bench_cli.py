"""``aicbf bench``'s arguments, kept apart from :mod:`aicbf_torch.bench` so that building the CLI's parser
(``aicbf --help``) imports no torch."""

from __future__ import annotations

import argparse


def _run(args: argparse.Namespace) -> int:
    from .bench import bench_main

    return bench_main(args)


def add_bench_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``aicbf bench [--out FILE.json] [--quick]`` to the CLI's subparsers."""
    parser = subparsers.add_parser("bench", help="per-step cost of the closed loop, eager and compiled, against "
                                   "the JAX peer; writes JSON")
    parser.add_argument("--out", default=None, help="write the JSON result here")
    parser.add_argument("--quick", action="store_true", help="short runs, one repeat (a smoke test, not figures)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--scale", type=float, default=1.0, help="multiply every run's step count")
    parser.add_argument("--no-peer", action="store_true", help="skip the JAX peer")
    parser.add_argument("--no-export", action="store_true",
                        help="skip the exported (AOTInductor) stages and their cold builds of about a minute each")
    parser.set_defaults(func=_run)
    return parser


__all__ = ["add_bench_command"]
