"""Seeded noise of the simulated vision board: pixel flips, dropped frames, exposure jitter.

Every random stream is derived from ``(seed, owner, purpose)`` with
``numpy.random.SeedSequence`` (never Python's ``hash()``, which is salted per
process), and each purpose has its own stream: switching one kind of noise
on or off leaves the draws of the others unchanged.

Draws are made in blocks (``_Block``): one generator call per few thousand
frames instead of several per frame.  The values served are the generator's
stream in order, so a run stays a pure function of its seed; only the
position draws drop a block's tail when a frame needs more than is left,
which keeps them i.i.d. uniform.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sim_backends.settings import BoardSettings, NoiseSettings


def _text_key(text: str) -> int:
    # A leading 0x01 byte keeps "a" and "\0a" apart; the int is arbitrary-size,
    # which SeedSequence accepts as a spawn-key word.
    return int.from_bytes(b"\x01" + text.encode("utf-8"), "big")


def rng_stream(seed: int, owner: str, purpose: str) -> np.random.Generator:
    """A PCG64 generator that depends only on ``(seed, owner, purpose)``.

    ``seed`` must be a non-negative int; ``owner`` is e.g. a view name
    ("left") or "scene", ``purpose`` what the draws are for ("pixels").
    """
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    sequence = np.random.SeedSequence(entropy=seed, spawn_key=(_text_key(owner), _text_key(purpose)))
    return np.random.Generator(np.random.PCG64(sequence))


# Draws per generator call.  Small enough that one refill stays a few tens of microseconds
# (4096 binomial draws took ~450 us, and both boards refilled in the same cycle: a missed
# deadline every 4 s in real time), large enough that refills cost ~0.1 us per frame.
_BLOCK = 256


class _Block:
    """Values of ``draw(n)`` (a list or an array) handed out in order, ``n = _BLOCK`` at a time."""

    def __init__(self, draw: Callable[[int], Sequence[Any]]) -> None:
        self._draw = draw
        # The first block now, at construction: drawing it in the first frames costs
        # a few hundred us, a missed deadline in a real-time run.
        self._values: Sequence[Any] = draw(_BLOCK)
        self._next = 0

    def next(self) -> Any:
        """The next value."""
        if self._next == len(self._values):
            self._values, self._next = self._draw(_BLOCK), 0
        value = self._values[self._next]
        self._next += 1
        return value

    def take(self, count: int) -> Sequence[Any]:
        """The next ``count`` values; a block's tail too short for them is dropped."""
        start = self._next
        if start + count > len(self._values):
            self._values, start = self._draw(_BLOCK if count <= _BLOCK else count), 0
        self._next = start + count
        return self._values[start : start + count]


class BoardNoise:
    """The noise of one simulated board; one call of each method per frame, in frame order."""

    def __init__(
        self, noise: NoiseSettings, board: BoardSettings, seed: int, view: str, *, pixels: int
    ) -> None:
        """``pixels``: the frame size (width x height) ``flip_pixels`` will be given."""
        self._flip_prob = noise.pixel_flip_prob
        self._drop_prob = noise.drop_prob
        self._jitter_s = noise.exposure_jitter_s
        # Grey level -> its inversion, as a lookup table.
        self._invert = (
            np.where(np.arange(256) >= board.threshold, board.background_level, board.target_level)
            .astype(np.uint8)
            .tobytes()
        )
        jitter = rng_stream(seed, view, "exposure_jitter")
        drops = rng_stream(seed, view, "drops")
        self._offsets = _Block(
            lambda n: (self._jitter_s * np.clip(jitter.standard_normal(n), -3.0, 3.0)).tolist()
        )
        self._drops = _Block(lambda n: (drops.random(n) < self._drop_prob).tolist())
        counts, positions = rng_stream(seed, view, "flip_counts"), rng_stream(seed, view, "pixels")
        p = self._flip_prob
        self._pixels = pixels
        self._flip_counts = _Block(lambda n: counts.binomial(pixels, p, n).tolist())
        # floor(U * pixels) with U in [0, 1) is uniform on 0..pixels-1 (pixels < 2^53).
        self._positions = _Block(lambda n: (positions.random(n) * pixels).astype(np.intp).tolist())

    def exposure_offset(self) -> float:
        """Offset of this frame's exposure from its nominal time, s: Gaussian, clipped to +-3 sigma."""
        if self._jitter_s == 0.0:
            return 0.0
        return self._offsets.next()

    def dropped(self) -> bool:
        """Whether this frame is lost on the link."""
        if self._drop_prob == 0.0:
            return False
        return self._drops.next()

    def flip_pixels(self, image: NDArray[np.uint8]) -> int:
        """Invert random pixels of ``image`` (C-contiguous) in place; return how many were drawn.

        An inverted pixel takes the background level if it was at or above the
        threshold, else the target level.  The count is drawn from
        Binomial(pixels, p) and the positions uniformly with replacement (a
        pixel drawn twice is inverted once): O(count), not O(pixels), per frame.
        """
        if self._flip_prob == 0.0:
            return 0
        if image.size != self._pixels:
            raise ValueError(f"a frame of {image.size} pixels; this board's frames have {self._pixels}")
        count = self._flip_counts.next()
        if count == 0:
            return 0
        # A few pixels a frame: plain indexing of the frame's bytes beats numpy's fancy indexing.
        # Each distinct position once, so a pixel drawn twice is inverted once.
        flat = image.data.cast("B")  # C-contiguous frames only (TypeError otherwise)
        invert = self._invert
        for i in set(self._positions.take(count)):
            flat[i] = invert[flat[i]]
        return count
