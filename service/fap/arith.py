"""Adaptive arithmetic coder of the MPEG-4 FBA predictive FAP/BAP coder.

H.263 Annex E style coder with 16-bit registers and zero-run stuffing after 22 zeros
(``mpeg4_fba.md`` section 5). Cumulative frequency tables are *decreasing*: ``cumul[0]`` is
the total and symbol 0 owns the top of the interval.

Both sides keep the reference decoder's behaviour: the decoder reads 16 bits ahead through the
stuffing filter and, after a segment, the caller rewinds 14 raw bit positions.
"""

from __future__ import annotations

from bisect import bisect_left

import numpy as np

__all__ = [
    "TOP",
    "Q1",
    "Q2",
    "Q3",
    "MAX_FREQ",
    "MAX_ZEROS",
    "REWIND_BITS",
    "AdaptiveModel",
    "ArithEncoder",
    "ArithDecoder",
    "BitReader",
    "StreamError",
]

TOP = 65535
Q1 = 16384
Q2 = 32768
Q3 = 49152
MAX_FREQ = 16383
MAX_ZEROS = 22
REWIND_BITS = 14


class StreamError(ValueError):
    """Malformed or truncated bit data (the FBA layer wraps it into ``FbaError``)."""


class AdaptiveModel:
    """Adaptive frequency model over ``n`` symbols (an inter-frame model).

    Parameters
    ----------
    n : int
        Alphabet size, at least 1.

    Notes
    -----
    ``neg_cumul`` holds ``-cumul`` (increasing, so it can be searched with ``searchsorted``):
    ``cumul[k]`` for ``k < n`` is the frequency of symbols ``k..n-1``, ``cumul[n] = 0``.
    """

    __slots__ = ("n", "freq", "neg_cumul")

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError(f"alphabet size must be at least 1, got {n}")
        self.n = n
        # plain lists: the alphabets are small (tens of symbols) and every symbol coded
        # touches them a few times, where numpy's per-call cost is several times the work
        self.freq: list[int] = [1] * n
        self.neg_cumul: list[int] = list(range(-n, 1))

    def total(self) -> int:
        """``cumul[0]``, the sum of all frequencies."""
        return -self.neg_cumul[0]

    def bounds(self, symbol: int) -> tuple[int, int]:
        """``(cumul[symbol], cumul[symbol + 1])``."""
        neg = self.neg_cumul
        return -neg[symbol], -neg[symbol + 1]

    def find(self, cum: int) -> int:
        """Return the symbol ``s`` with ``cumul[s + 1] <= cum < cumul[s]``."""
        return bisect_left(self.neg_cumul, -cum) - 1

    def update(self, symbol: int) -> None:
        """Count one occurrence of ``symbol`` (halving all counts first at ``MAX_FREQ``)."""
        neg = self.neg_cumul
        if neg[0] == -MAX_FREQ:
            freq = self.freq = [(f + 1) // 2 for f in self.freq]
            acc = 0
            for k in range(self.n - 1, -1, -1):
                acc -= freq[k]
                neg[k] = acc
        self.freq[symbol] += 1
        for k in range(symbol + 1):
            neg[k] -= 1


class ArithEncoder:
    """Encoder of one arithmetic-coded segment; ``flush`` ends it.

    Attributes
    ----------
    bits : list of int
        Bits emitted so far, stuffing included.
    zero_run : int
        Zeros emitted since the last one (after ``flush``: the run at the segment's end).
    """

    __slots__ = ("low", "high", "pending", "zero_run", "bits")

    def __init__(self) -> None:
        self.low = 0
        self.high = TOP
        self.pending = 0
        self.zero_run = 0
        self.bits: list[int] = []

    def _emit(self, bit: int) -> None:
        if self.zero_run == MAX_ZEROS:
            self.bits.append(1)
            self.zero_run = 0
        self.bits.append(bit)
        self.zero_run = self.zero_run + 1 if bit == 0 else 0

    def _output(self, bit: int) -> None:
        self._emit(bit)
        for _ in range(self.pending):
            self._emit(1 - bit)
        self.pending = 0

    def encode(self, c_high: int, c_low: int, total: int) -> None:
        """Code the symbol that owns ``[c_low, c_high)`` of ``total``."""
        length = self.high - self.low + 1
        self.high = self.low - 1 + length * c_high // total
        self.low = self.low + length * c_low // total
        while True:
            if self.high < Q2:
                self._output(0)
            elif self.low >= Q2:
                self._output(1)
                self.low -= Q2
                self.high -= Q2
            elif self.low >= Q1 and self.high < Q3:
                self.pending += 1
                self.low -= Q1
                self.high -= Q1
            else:
                break
            self.low *= 2
            self.high = 2 * self.high + 1

    def encode_uniform(self, symbol: int, n: int) -> None:
        """Code ``symbol`` with a fresh uniform model over ``n`` symbols (intra models)."""
        self.encode(n - symbol, n - symbol - 1, n)

    def encode_adaptive(self, model: AdaptiveModel, symbol: int) -> None:
        """Code ``symbol`` with ``model`` and update the model."""
        neg = model.neg_cumul
        self.encode(-neg[symbol], -neg[symbol + 1], -neg[0])
        model.update(symbol)

    def flush(self) -> list[int]:
        """End the segment and return its bits (``zero_run`` keeps the final run)."""
        self.pending += 1
        self._output(0 if self.low < Q1 else 1)
        return self.bits


class BitReader:
    """MSB-first reader over a byte string, with a movable bit position.

    Parameters
    ----------
    data : bytes
    """

    __slots__ = ("bits", "pos", "n_bits")

    def __init__(self, data: bytes) -> None:
        self.bits: list[int] = np.unpackbits(np.frombuffer(data, dtype=np.uint8)).tolist()
        self.pos = 0
        self.n_bits = len(self.bits)

    def bit(self) -> int:
        """Read one bit."""
        if self.pos >= self.n_bits:
            raise StreamError(f"unexpected end of data at bit {self.pos}")
        b = self.bits[self.pos]
        self.pos += 1
        return b

    def read(self, n: int) -> int:
        """Read an ``n``-bit unsigned integer."""
        if self.pos + n > self.n_bits:
            raise StreamError(f"unexpected end of data at bit {self.n_bits} (wanted {n} bits "
                              f"at bit {self.pos})")
        v = 0
        for b in self.bits[self.pos : self.pos + n]:
            v = (v << 1) | b
        self.pos += n
        return v

    def peek_aligned(self) -> int | None:
        """Peek at the 32 bits after the stuffing that would precede a start code, or None at EOF.

        Like the reference ``nextbits_bytealigned``: skip the rest of the current byte, or a
        whole byte when already aligned, then look at 32 bits. The position is unchanged.
        """
        start = (self.pos // 8 + 1) * 8
        if start + 32 > self.n_bits:
            return None
        v = 0
        for b in self.bits[start : start + 32]:
            v = (v << 1) | b
        return v

    def skip_stuffing(self) -> None:
        """Consume the stuffing before a start code (rest of the byte, or a whole byte)."""
        self.pos = (self.pos // 8 + 1) * 8


class ArithDecoder:
    """Decoder of arithmetic-coded segments reading from a ``BitReader``."""

    __slots__ = ("reader", "low", "high", "code", "zero_run")

    def __init__(self, reader: BitReader) -> None:
        self.reader = reader
        self.low = 0
        self.high = TOP
        self.code = 0
        self.zero_run = 0

    def _bit(self) -> int:
        b = self.reader.bit()
        if self.zero_run == MAX_ZEROS:
            if b == 0:
                raise StreamError(
                    f"zero-run stuffing error at bit {self.reader.pos - 1}: "
                    f"{MAX_ZEROS} zeros not followed by a stuffing '1'"
                )
            b = self.reader.bit()
            self.zero_run = 1 if b == 0 else 0
            return b
        self.zero_run = self.zero_run + 1 if b == 0 else 0
        return b

    def reset(self) -> None:
        """Start a segment: clear the registers and read the 16-bit look-ahead."""
        self.zero_run = 0
        self.low = 0
        self.high = TOP
        code = 0
        for _ in range(16):
            code = 2 * code + self._bit()
        self.code = code

    def end_segment(self) -> None:
        """Rewind the look-ahead (14 raw bit positions) before the raw bits that follow."""
        self.reader.pos -= REWIND_BITS

    def _cum(self, total: int) -> int:
        length = self.high - self.low + 1
        cum = ((self.code - self.low + 1) * total - 1) // length
        if not 0 <= cum < total:
            raise StreamError(f"corrupt arithmetic-coded data before bit {self.reader.pos}")
        return cum

    def _narrow(self, c_high: int, c_low: int, total: int) -> None:
        length = self.high - self.low + 1
        self.high = self.low - 1 + length * c_high // total
        self.low = self.low + length * c_low // total
        while True:
            if self.high < Q2:
                pass
            elif self.low >= Q2:
                self.code -= Q2
                self.low -= Q2
                self.high -= Q2
            elif self.low >= Q1 and self.high < Q3:
                self.code -= Q1
                self.low -= Q1
                self.high -= Q1
            else:
                break
            self.low *= 2
            self.high = 2 * self.high + 1
            self.code = 2 * self.code + self._bit()

    def decode_uniform(self, n: int) -> int:
        """Decode a symbol of a fresh uniform model over ``n`` symbols."""
        cum = self._cum(n)
        symbol = n - cum - 1
        self._narrow(n - symbol, n - symbol - 1, n)
        return symbol

    def decode_adaptive(self, model: AdaptiveModel) -> int:
        """Decode a symbol with ``model`` and update the model."""
        total = model.total()
        cum = self._cum(total)
        symbol = model.find(cum)
        c_high, c_low = model.bounds(symbol)
        self._narrow(c_high, c_low, total)
        model.update(symbol)
        return symbol
