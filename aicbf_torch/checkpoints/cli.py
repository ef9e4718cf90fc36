"""``aicbf checkpoint inspect PATH [--json]`` and ``aicbf checkpoint export PATH --format F --out FILE``.

:func:`add_checkpoint_command` adds the ``checkpoint`` sub-command to an ``argparse`` sub-parser
set. ``PATH`` is a checkpoint file or a shipped checkpoint's name (``paper``, ``paper-full-output``).
"""

from __future__ import annotations

import argparse
import json

from ..exceptions import ConfigError

USAGE = """\
  aicbf checkpoint inspect PATH [--json]
      what a checkpoint holds: architecture, law, scenario, tensor shapes and dtypes, the file's
      SHA-256 and format version (read without unpickling anything)
  aicbf checkpoint export PATH --format torch-export|onnx --out FILE
      the trained observer's rates zhat_dot = rates(zhat (B, N, n), y (B, N, p)) as a torch.export
      program (.pt2) or ONNX, usable without aicbf_torch

PATH is a checkpoint file or a shipped checkpoint by name: paper, paper-full-output."""


def cmd_inspect(args: argparse.Namespace) -> int:
    """Print what the checkpoint holds (text, or JSON with ``--json``); nothing is unpickled."""
    from .describe import describe_checkpoint, format_description

    desc = describe_checkpoint(args.path)
    print(json.dumps(desc, indent=2) if args.json else format_description(desc))
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """Export the checkpoint's observer rates; print the signature and how to load the file."""
    from ..outputs import check_output_file
    from .export import export_observer
    from .observer import read_checkpoint_info

    out = check_output_file(args.out, "--out")
    info = read_checkpoint_info(args.path)
    if info.architecture.get("network") == "user_module":
        raise ConfigError(
            f"checkpoint {info.path!r} holds a user network ({info.architecture.get('class')}), which the command "
            "line cannot rebuild; export it in Python: aicbf_torch.checkpoints.export_observer(path, out, fmt, "
            "module=MyNet(...))"
        )
    sig = export_observer(info.path, out, args.format)
    print(f"exported the rates of {info.path} ({info.architecture.get('network')}, B={info.batch}, "
          f"N={info.n_agents}) to {out} as {args.format}:")
    print("  zhat_dot = rates(zhat, y), the observer's vector field with the trained weights fixed")
    for line in sig.describe().splitlines():
        print(f"  {line}")
    if args.format == "torch-export":
        print(f"load without aicbf_torch: torch.export.load({str(out)!r}).module()(zhat, y)")
    else:
        print(f"run in any ONNX runtime with inputs 'zhat' and 'y', e.g. onnx.reference.ReferenceEvaluator("
              f"{str(out)!r}).run(None, {{'zhat': zhat, 'y': y}})")
    return 0


def add_checkpoint_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Add ``checkpoint`` (``inspect``, ``export``) to ``subparsers``; returns its parser."""
    from .export_formats import FORMATS

    p = subparsers.add_parser("checkpoint", help="inspect an observer checkpoint, or export its observer",
                              description=USAGE, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="checkpoint_command", metavar="{inspect,export}", required=True)
    inspect = sub.add_parser(
        "inspect", help="print the architecture, law, scenario, tensors and checksum",
        description="Print what an observer checkpoint holds: the network and its settings, the batch and agent "
                    "shapes, the learning law, the scenario it was trained on, every tensor's name, shape and dtype, "
                    "the file's SHA-256 and the format version. Nothing is unpickled; --json prints the same as JSON.")
    inspect.add_argument("path", help="checkpoint file, or a shipped checkpoint: paper, paper-full-output")
    inspect.add_argument("--json", action="store_true", help="print JSON instead of text")
    inspect.set_defaults(func=cmd_inspect)
    export = sub.add_parser(
        "export", help="the observer's rates as a torch.export program (.pt2) or ONNX, usable without aicbf_torch",
        description="Export zhat_dot = rates(zhat (B, N, n), y (B, N, p)) -> (B, N, n), the trained observer's "
                    "vector field, with B and N those of the checkpoint.")
    export.add_argument("path", help="checkpoint file, or a shipped checkpoint: paper, paper-full-output")
    export.add_argument("--format", choices=FORMATS, default="torch-export",
                        help="torch-export (a .pt2 file for torch.export.load, the default) or onnx (needs "
                             "pip install 'aicbf-torch[export]')")
    export.add_argument("--out", required=True, help="the file to write, e.g. observer.pt2 or observer.onnx")
    export.set_defaults(func=cmd_export)
    return p


__all__ = ["add_checkpoint_command"]
