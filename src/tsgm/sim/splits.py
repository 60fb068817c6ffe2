"""House splits: disjoint seed ranges, sized like Gibson's image-goal split (72 / 14 / 14)."""

from __future__ import annotations

SPLITS: dict[str, range] = {
    "train": range(1000, 1072),
    "val": range(2000, 2014),
    "test": range(3000, 3014),
}


def split_seeds(split: str) -> list[int]:
    """House seeds of ``split``; an unknown split name raises a ValueError naming the choices."""
    try:
        return list(SPLITS[split])
    except KeyError:
        raise ValueError(f"unknown split {split!r}; choose one of {sorted(SPLITS)}") from None


def split_of(seed: int) -> str | None:
    """The split a house seed belongs to, or None for a seed outside every split."""
    for name, seeds in SPLITS.items():
        if seed in seeds:
            return name
    return None
