"""Regenerate tests/golden/golden.npz from the current code: ``python -m tests.golden.make``.

Only do this deliberately (a change of the recorded behaviour that is explained in the commit message).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from tests.golden.cases import all_records

if __name__ == "__main__":
    path = Path(__file__).with_name("golden.npz")
    records = all_records()
    np.savez_compressed(path, **records)
    print(f"wrote {len(records)} arrays to {path}")
