"""Splitting the frames of a dataset into parts that never separate a sequence."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from perception.store.reader import Dataset
from perception.validation import finite_array, integer


def split_by_sequence(dataset, fractions=(0.2, 0.8), seed: int = 0) -> list[np.ndarray]:
    """Split frames into parts of about the given sizes without separating any sequence.

    Sequences are shuffled (with ``seed``) and each is given whole to the part furthest below
    its target number of frames, after every part has received one sequence. So validation and
    test frames never share a drive, as in the method paper's evaluation.

    Parameters
    ----------
    dataset : Dataset or sequence of str
        A dataset (or view) or the sequence name of each frame.
    fractions : sequence of float, default=(0.2, 0.8)
        Target share of frames of each part; positive, summing to 1.
    seed : int, default=0
        Seed of the shuffle.

    Returns
    -------
    list of ndarray of int
        For each part, the sorted positions of its frames in ``dataset`` (use ``dataset[idx]``
        for a view).

    Raises
    ------
    TypeError
        If ``dataset`` is neither a Dataset nor a sequence of str, or ``seed`` not an integer.
    ValueError
        If ``fractions`` are invalid or there are fewer sequences than parts.
    """
    if isinstance(dataset, Dataset):
        seqs = dataset.sequences
    elif isinstance(dataset, Sequence | np.ndarray) and not isinstance(dataset, str | bytes):
        seqs = list(dataset)
        bad = next((s for s in seqs if not isinstance(s, str | np.str_)), None)
        if bad is not None:
            raise TypeError(f"dataset must be a Dataset or a sequence of str, got an entry of "
                            f"type {type(bad).__name__}")
    else:
        raise TypeError(f"dataset must be a Dataset or a sequence of str, got "
                        f"{type(dataset).__name__}")
    seed = integer(seed, "seed", minimum=0)
    frac = finite_array(fractions, "fractions", ndim=1)
    if frac.size < 1 or np.any(frac <= 0) or abs(frac.sum() - 1.0) > 1e-9:
        raise ValueError(f"fractions must be positive and sum to 1, got {frac.tolist()}")
    names, codes = np.unique(np.asarray(seqs, dtype=object).astype(str), return_inverse=True)
    if len(names) < len(frac):
        raise ValueError(f"dataset has {len(names)} sequences, fewer than the {len(frac)} parts "
                         "requested")
    sizes = np.bincount(codes, minlength=len(names))
    order = np.random.default_rng(seed).permutation(len(names))
    target = frac * len(seqs)
    filled = np.zeros(len(frac))
    part_of = np.empty(len(names), dtype=np.int64)
    for rank, s in enumerate(order):
        p = rank if rank < len(frac) else int(np.argmax(target - filled))
        part_of[s] = p
        filled[p] += sizes[s]
    return [np.flatnonzero(part_of[codes] == p) for p in range(len(frac))]
