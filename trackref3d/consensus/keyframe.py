"""Visibility-aware keyframes (METHOD.md, Stage 2, step 4): the view a track is described in.

With ``A_t`` the mask area (pixels) in view t of the track and ``A_med`` the median area over the
track (``numpy.median``: the mean of the two middle areas for an even count),

    v_t = A_t * exp(-(sqrt(A_t) - sqrt(A_med))^2 / (2 sigma^2)),   sigma = 100 px,

and the keyframe is ``argmax_t v_t``: large masks win unless they are far above the track's typical
size (a merge with a neighbour, a close-up truncated view). Strategies (the paper's ablation):

- ``weighted`` (default): argmax v_t;
- ``max`` / ``min``: the largest / smallest mask;
- ``median``: the mask whose area is nearest ``A_med``;
- ``random``: uniform over the track's masks, from the given seed.

Masks of zero area are never chosen while the track has a non-empty mask (they are left out before
any strategy, including the median). Ties go to the earliest mask in the given (capture) order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from trackref3d.errors import ConfigError

STRATEGIES = ("weighted", "max", "min", "median", "random")
SIGMA = 100.0  # pixels, the paper's default


def check_strategy(strategy: str, where: str = "keyframe") -> str:
    if strategy not in STRATEGIES:
        raise ConfigError(where, f"unknown keyframe strategy {strategy!r}; choose from {', '.join(STRATEGIES)}")
    return strategy


def check_sigma(sigma: float, where: str = "sigma") -> float:
    if isinstance(sigma, bool) or not isinstance(sigma, (int, float)) or not np.isfinite(sigma) or sigma <= 0:
        raise ConfigError(where, f"sigma must be a positive number of pixels, got {sigma!r}")
    return float(sigma)


def _areas(areas: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(areas, dtype=np.float64).reshape(-1)
    if a.size == 0:
        raise ValueError("keyframe: a track needs at least one mask")
    if not np.isfinite(a).all() or (a < 0).any():
        raise ValueError("keyframe: mask areas must be finite and >= 0")
    return a


def visibility_scores(areas: Sequence[float] | np.ndarray, sigma: float = SIGMA) -> np.ndarray:
    """float64 ``(T,)``: v_t for the areas ``(T,)`` in pixels (the median over all of them)."""
    a = _areas(areas)
    sigma = check_sigma(sigma)
    med = float(np.median(a))
    return a * np.exp(-((np.sqrt(a) - np.sqrt(med)) ** 2) / (2.0 * sigma**2))


def select_keyframe(
    areas: Sequence[float] | np.ndarray,
    strategy: str = "weighted",
    *,
    sigma: float = SIGMA,
    rng: np.random.Generator | int | None = None,
) -> int:
    """Index into ``areas`` ``(T,)`` (pixels, capture order) of the keyframe by ``strategy``.

    ``rng`` is used by ``random`` only (a Generator, or a seed; None: seed 0). Zero-area masks are
    skipped while a non-empty one exists; ties go to the lowest index.
    """
    check_strategy(strategy)
    a = _areas(areas)
    candidates = np.flatnonzero(a > 0)
    if candidates.size == 0:
        candidates = np.arange(a.size)
    sub = a[candidates]
    if strategy == "weighted":
        k = int(np.argmax(visibility_scores(sub, sigma)))
    elif strategy == "max":
        k = int(np.argmax(sub))
    elif strategy == "min":
        k = int(np.argmin(sub))
    elif strategy == "median":
        k = int(np.argmin(np.abs(sub - np.median(sub))))
    else:
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(0 if rng is None else rng)
        k = int(gen.integers(sub.size))
    return int(candidates[k])


def track_rng(seed: int, track_id: int) -> np.random.Generator:
    """The generator of a track's random keyframe: a function of ``(seed, track_id)`` only, so the choice
    does not depend on the order in which tracks are processed."""
    return np.random.default_rng(np.random.SeedSequence(abs(int(seed)), spawn_key=(abs(int(track_id)), int(track_id) < 0)))
