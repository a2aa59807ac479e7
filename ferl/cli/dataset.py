"""``ferl dataset import``: the published FERL pickles -> the project's trace/trajectory files."""

from __future__ import annotations

import argparse

from ferl.cli.main import COMMANDS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dataset", help=COMMANDS["dataset"][1])
    dsub = p.add_subparsers(dest="dataset_command", metavar="ACTION", required=True)
    imp = dsub.add_parser("import", help="convert an original traces_*.p / demos_*.p pickle (restricted unpickler)")
    imp.add_argument("path", help="original pickle file")
    imp.add_argument("--feature", help="feature name of a traces file (default: from the file name)")
    imp.add_argument("--out", required=True, help="output directory")
    imp.set_defaults(func=_import)


def _import(args: argparse.Namespace) -> int:
    from ferl.io.dataset import import_dataset

    files = import_dataset(args.path, args.out, args.feature)
    print(f"imported {len(files)} items from {args.path} into {args.out}")
    return 0
