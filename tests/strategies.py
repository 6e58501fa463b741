"""Hypothesis strategies shared by the reader property tests of both packages."""

from __future__ import annotations

from hypothesis import strategies as st


class Seeds(dict):
    """file name -> valid bytes (a short repr: hypothesis prints the fixtures of a failing example)."""

    def __repr__(self):
        return f"Seeds({sorted(self)})"


def mutations(data: bytes):
    """Random bytes, ``data`` truncated anywhere, ``data`` with bytes flipped, a valid head + random tail."""
    flips = st.lists(st.tuples(st.integers(0, len(data) - 1), st.integers(1, 255)), min_size=1, max_size=8)

    def flip(changes):
        b = bytearray(data)
        for i, x in changes:
            b[i] ^= x
        return bytes(b)

    return st.one_of(
        st.binary(max_size=300),
        st.integers(0, len(data)).map(lambda n: data[:n]),
        flips.map(flip),
        st.tuples(st.integers(0, min(len(data), 64)), st.binary(max_size=200)).map(lambda t: data[: t[0]] + t[1]),
    )
