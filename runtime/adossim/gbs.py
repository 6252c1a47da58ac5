"""Graph-based Behaviour Selection (GBS): thesis §4.3.3–4.3.5, algorithm 6.

Every behaviour carries a *behavioural-channel vector* (§4.3.4): one value per channel —
body motion, gaze, speech, emotional expression — each one of

* ``x`` nothing said about the channel,
* ``a`` specified absence of content (no speech, no pointing),
* ``p`` positive content (a smile, a clear point),
* ``n`` negative content (echolalia, gaze that avoids the target).

Two behaviours are compatible when no channel holds one of the forbidden pairs {n, p}, {n, a},
{p, a}. For a task, the candidates are the behaviours of each relevant feature's configured
value; the compatibility graph joins compatible candidates of *different* features (one
behaviour per feature, so the graph is k-partite), and GBS returns a maximum clique of it.

How the maximum clique is found (exact, not a heuristic). Under the rule above a set of
behaviours is pairwise compatible exactly when, on every channel, its non-``x`` values are all
the same letter. So every clique has a *signature*: per channel the common non-``x`` letter, or
``x`` when all its members leave the channel unspecified (4⁴ = 256 signatures). For each
signature the maximum cliques with exactly that signature are counted in closed form (a
product of per-feature fit counts, corrected by inclusion–exclusion over the letters the
signature requires), and one clique is *unranked* from a single uniform draw over all of them.
The choice is therefore uniform over the maximum cliques, and costs well under a millisecond
where enumerating them (networkx `find_cliques`, kept below as
`maximum_cliques` for the tests that check GBS against it) grows with the product of the
candidates per feature — 3¹¹ cliques for an eleven-feature ADOS task. `rng` (the session's
seeded stream) makes the draw; without it, or with a single maximum clique, rank 0 is taken and
no random number is consumed.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Hashable, Sequence
from typing import TYPE_CHECKING, Protocol, TypeVar

import numpy as np

if TYPE_CHECKING:
    import networkx as nx

CHANNELS = ("body", "gaze", "speech", "emotion")
CHANNEL_VALUES = frozenset("xapn")
FORBIDDEN_PAIRS = frozenset({frozenset("np"), frozenset("na"), frozenset("pa")})
CONTENT = "apn"  # the values that say something about a channel
WORLDS: tuple[str, ...] = tuple("".join(w) for w in itertools.product(CONTENT, repeat=len(CHANNELS)))
SIGNATURES: tuple[str, ...] = tuple("".join(s) for s in itertools.product("x" + CONTENT, repeat=len(CHANNELS)))


class Candidate(Protocol):
    @property
    def id(self) -> str: ...
    @property
    def feature(self) -> str: ...
    @property
    def channels(self) -> str: ...


C = TypeVar("C", bound=Candidate)
N = TypeVar("N", bound=Hashable)


def check_channels(vector: str) -> str:
    """Validate a channel vector such as ``"xpnx"``; raise ValueError naming the problem."""
    if len(vector) != len(CHANNELS) or not set(vector) <= CHANNEL_VALUES:
        raise ValueError(
            f"a channel vector is {len(CHANNELS)} letters from x, a, p, n ({', '.join(CHANNELS)}), not {vector!r}"
        )
    return vector


def channels_compatible(a: str, b: str) -> bool:
    """True when no channel pairs two of p, n, a (x goes with anything, equal values agree)."""
    return all(frozenset((u, v)) not in FORBIDDEN_PAIRS for u, v in zip(a, b, strict=True))


def fits(channels: str, signature: str) -> bool:
    """Whether a behaviour can belong to a clique of this signature (or be chosen in this world:
    a signature without ``x``): each channel unspecified or equal to the signature's letter."""
    return all(v == "x" or v == s for v, s in zip(channels, signature, strict=True))


def worlds_of(channels: str) -> int:
    """The worlds (signatures without ``x``, as a bit set over `WORLDS`) a behaviour fits.

    A set of behaviours is pairwise compatible exactly when some world fits them all, so a
    choice of one behaviour per feature exists when the features' world sets intersect.
    """
    return sum(1 << i for i, world in enumerate(WORLDS) if fits(channels, world))


# --------------------------------------------------------------------------- the graph view (algorithm 6)


def compatibility_graph(candidates: Sequence[Candidate]) -> nx.Graph[str]:
    """Vertices: candidate ids (attribute `feature`); edges: compatible pairs of different features."""
    import networkx as nx

    graph: nx.Graph[str] = nx.Graph()
    for c in candidates:
        graph.add_node(c.id, feature=c.feature)
    for i, a in enumerate(candidates):
        for b in candidates[i + 1 :]:
            if a.feature != b.feature and channels_compatible(a.channels, b.channels):
                graph.add_edge(a.id, b.id)
    return graph


def maximum_cliques(graph: nx.Graph[N]) -> list[tuple[N, ...]]:
    """Every maximum clique of `graph`, each as a sorted tuple, in sorted order (by enumeration:
    the reference that `gbs` is tested against, exponential in the number of features)."""
    import networkx as nx

    if graph.number_of_nodes() == 0:
        return []
    cliques = [tuple(sorted(c, key=str)) for c in nx.find_cliques(graph)]
    size = max(len(c) for c in cliques)
    return sorted({c for c in cliques if len(c) == size}, key=lambda c: tuple(map(str, c)))


# --------------------------------------------------------------------------- counting and unranking


_LETTER = {"x": 0, "a": 1, "p": 2, "n": 3}
_CODE = {s: i for i, s in enumerate(SIGNATURES)}  # a channel vector's row in `_Tables.fit` (base 4 over x, a, p, n)


def _code(channels: str) -> int:
    try:
        return _CODE[channels]
    except KeyError:
        check_channels(channels)  # raises, naming the problem
        raise


class _Tables:
    """Constant tables over the 256 channel vectors and the 256 signatures (both in `SIGNATURES` order).

    fit[v, s]        vector v fits signature s (`fits`); fit_count the same as integers
    is_world[s]      s has no x
    specified[v]     bit set of the channels vector v does not leave x
    """

    def __init__(self) -> None:
        letters = np.array([[_LETTER[v] for v in s] for s in SIGNATURES], dtype=np.int8)  # (256, 4)
        vec, sig = letters[:, None, :], letters[None, :, :]
        self.fit: np.ndarray = ((vec == 0) | (vec == sig)).all(axis=2)
        self.is_world: np.ndarray = (letters != 0).all(axis=1)
        self.fit_count: np.ndarray = self.fit.astype(np.int64)
        self.specified: np.ndarray = ((letters != 0) * (1 << np.arange(len(CHANNELS)))).sum(axis=1)


_OR = np.bitwise_or.outer(np.arange(16), np.arange(16))  # _OR[seen, witnessed]: the channels seen after
_TABLES = _Tables()  # read-only constants, built once at import (about a millisecond)


class _Groups:
    """The candidates grouped by feature (in order of first appearance), with their fit counts."""

    def __init__(self, candidates: Sequence[Candidate]) -> None:
        group_of: dict[str, int] = {}
        self.index: list[list[int]] = []
        for pos, c in enumerate(candidates):
            g = group_of.setdefault(c.feature, len(group_of))
            if g == len(self.index):
                self.index.append([])
            self.index[g].append(pos)
        self.codes = [_code(c.channels) for c in candidates]
        self.masks = [int(_TABLES.specified[code]) for code in self.codes]
        self.small = math.prod(len(positions) for positions in self.index) < 2**62  # clique counts fit in int64
        rows = _TABLES.fit_count[self.codes]
        self.fitting: np.ndarray = np.stack([rows[positions].sum(axis=0) for positions in self.index])
        # fitting[g, s]: how many candidates of feature g fit signature s

    def counts(self) -> tuple[int, np.ndarray]:
        """The size of a maximum clique, and per signature the number of maximum cliques with
        exactly that signature (every required letter present).

        A signature holds a maximum clique only if `size` features have candidates fitting it;
        those features are the clique's. For each such set of features P, the choices from P that
        fit a signature s (F(s), a product of fit counts) are those of every exact signature below
        s (s with some letters turned to x); inclusion–exclusion undoes that sum. Channels are
        independent, so it runs one channel at a time (a Möbius transform on a 4×4×4×4 array).
        """
        present = self.fitting > 0
        sizes = present.sum(axis=0)
        size = int(sizes[_TABLES.is_world].max())
        exact = np.zeros(len(SIGNATURES), dtype=np.int64 if self.small else object)
        candidates = sizes == size  # only these signatures can hold a maximum clique
        if size == len(self.index):  # the common case: a clique of every feature exists
            patterns = [np.ones(size, dtype=bool)]
        else:
            patterns = list(np.unique(present[:, candidates], axis=1).T)
        for pattern in patterns:
            fitting = self.fitting[pattern] if self.small else self.fitting[pattern].astype(object)
            cube = fitting.prod(axis=0).reshape((4,) * len(CHANNELS))
            for axis in range(len(CHANNELS)):  # letters a, p, n of this channel minus its x
                letters = [slice(None)] * len(CHANNELS)
                blank = list(letters)
                letters[axis], blank[axis] = slice(1, None), slice(0, 1)
                cube[tuple(letters)] -= cube[tuple(blank)]
            here = candidates & (present == pattern[:, None]).all(axis=0)
            exact[here] = cube.reshape(-1)[here]
        return size, exact

    def unrank(self, signature: str, rank: int) -> list[int]:
        """The `rank`-th clique (candidate positions) of exact `signature`, over the features present.

        Features in order, within one the candidates in order; a backward table counts the ways
        to finish with every required letter witnessed (state: the bit set of witnessed channels).
        """
        column = _code(signature)
        required = sum(1 << c for c, letter in enumerate(signature) if letter != "x")
        groups = [
            [(pos, self.masks[pos] & required) for pos in positions if _TABLES.fit[self.codes[pos], column]]
            for positions in self.index
        ]
        groups = [g for g in groups if g]
        ways = np.zeros((len(groups) + 1, 16), dtype=np.int64 if self.small else object)
        ways[-1, required] = 1
        for i in range(len(groups) - 1, -1, -1):
            witnessed = np.bincount([w for _, w in groups[i]], minlength=16)
            ways[i] = (ways[i + 1][_OR] * witnessed[None, :]).sum(axis=1)
        chosen: list[int] = []
        seen = 0
        for i, group in enumerate(groups):
            for pos, wit in group:
                n = int(ways[i + 1, seen | wit])
                if rank < n:
                    chosen.append(pos)
                    seen |= wit
                    break
                rank -= n
        return chosen


def gbs(candidates: Sequence[C], rng: np.random.Generator | None = None) -> list[C]:
    """Algorithm 6: one behaviour per feature, all pairwise compatible (a maximum clique).

    The result covers every feature among the candidates whenever a fully compatible
    combination exists; callers that need full coverage check it (see `covers`). The clique is
    drawn uniformly among all maximum cliques with `rng`; rank 0 without it.
    """
    ids = [c.id for c in candidates]
    if len(set(ids)) != len(ids):
        raise ValueError("candidate ids must be unique")
    if not candidates:
        return []
    groups = _Groups(candidates)
    _, counts = groups.counts()
    total = int(counts.sum())
    rank = int(rng.integers(total)) if rng is not None and total > 1 else 0
    cumulative = np.cumsum(counts)
    s = int(np.searchsorted(cumulative, rank, side="right"))
    before = int(cumulative[s - 1]) if s else 0
    return [candidates[pos] for pos in sorted(groups.unrank(SIGNATURES[s], rank - before))]


def covers(selection: Sequence[Candidate], candidates: Sequence[Candidate]) -> bool:
    """Whether `selection` has exactly one behaviour for every feature among `candidates`."""
    features = [c.feature for c in selection]
    return len(features) == len(set(features)) and set(features) == {c.feature for c in candidates}
