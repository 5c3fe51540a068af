"""``lorna-geo check DATASET``: validate a dataset against the contract and summarise it."""

from __future__ import annotations

import argparse

from lorna_geo.cli.progress import TerminalProgress
from lorna_geo.dataset.contract import read_dataset
from lorna_geo.dataset.summary import summarize

NAME = "check"
HELP = "validate a dataset against the contract (DESIGN §4) and print a summary"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="dataset folder")
    p.add_argument("--no-images", action="store_true",
                   help="skip decoding images (only check that they exist)")


def run(args: argparse.Namespace) -> int:
    ds = read_dataset(args.dataset, check_images=not args.no_images,
                      progress=TerminalProgress("checking images"))
    print(f"{args.dataset}: OK")
    for line in summarize(ds).lines():
        print(f"  {line}")
    return 0
