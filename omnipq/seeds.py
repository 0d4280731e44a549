"""Seeds derived from stable keys, so that a random stream depends on what it is for
(a scan, a step, a role) and not on the process, the order or the run that draws it."""

from __future__ import annotations

import zlib

import numpy as np


def scan_key(scan_id: str) -> int:
    """A stable integer per scan id (seeds that do not depend on the run)."""
    return zlib.crc32(scan_id.encode())


def derived_seed(*keys: int) -> int:
    """A 32-bit seed from integer keys (independent streams per key tuple)."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1)[0])
