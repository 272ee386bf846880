"""Reproduce Sec. IV of the paper from Python (the same as ``marl-isac reproduce``).

    .venv/bin/python examples/reproduce_paper.py --quick results_quick/
"""

from __future__ import annotations

import argparse

from marl_isac.experiments.reproduction import parse_cli_config, reproduce


def main() -> None:
    """Run the reproduction and print the claims table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", nargs="?", default="results")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    result = reproduce(args.out, parse_cli_config(args.quick, False, None, None))
    for claim in result["claims"]:
        print(("holds  " if claim["holds"] else "fails  ") + claim["claim"] + ": " + claim["numbers"])


if __name__ == "__main__":
    main()
