"""Seeding: one integer seed in the config determines every random stream.

Streams are children of ``numpy.random.SeedSequence(seed)`` addressed by a stable key path
(strings and ints), so a stream does not depend on the order in which others were drawn and
the same key always gives the same numbers, in any process.
"""

from __future__ import annotations

import zlib

import numpy as np


def _key_to_int(part: str | int) -> int:
    if isinstance(part, (int, np.integer)):
        if part < 0:
            raise ValueError(f"seed key parts must be >= 0, got {part}")
        return int(part)
    return zlib.crc32(str(part).encode()) | (1 << 32)  # keeps strings apart from small ints


def seed_sequence(seed: int, *key: str | int) -> np.random.SeedSequence:
    """The seed sequence of the stream named ``key`` under the run seed ``seed``."""
    return np.random.SeedSequence(entropy=int(seed), spawn_key=tuple(_key_to_int(k) for k in key))


def generator(seed: int, *key: str | int) -> np.random.Generator:
    """A PCG64 generator for the stream named ``key`` under ``seed``."""
    return np.random.Generator(np.random.PCG64(seed_sequence(seed, *key)))


def int_seed(seed: int, *key: str | int) -> int:
    """A 32-bit integer seed for libraries that take ints (e.g. reservoirpy nodes)."""
    return int(seed_sequence(seed, *key).generate_state(1, dtype=np.uint32)[0])
