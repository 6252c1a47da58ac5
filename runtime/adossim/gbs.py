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
behaviour per feature, so the graph is k-partite), and GBS returns a maximum clique of it,
found with networkx. When several cliques are maximum, `rng` picks one (reproducible from the
session seed); without `rng` the first in a fixed order is taken.
"""

from __future__ import annotations

from collections.abc import Hashable, Sequence
from typing import TYPE_CHECKING, Protocol, TypeVar

if TYPE_CHECKING:
    import networkx as nx
    import numpy as np

CHANNELS = ("body", "gaze", "speech", "emotion")
CHANNEL_VALUES = frozenset("xapn")
FORBIDDEN_PAIRS = frozenset({frozenset("np"), frozenset("na"), frozenset("pa")})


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
    """Every maximum clique of `graph`, each as a sorted tuple, in sorted order."""
    import networkx as nx

    if graph.number_of_nodes() == 0:
        return []
    cliques = [tuple(sorted(c, key=str)) for c in nx.find_cliques(graph)]
    size = max(len(c) for c in cliques)
    return sorted({c for c in cliques if len(c) == size}, key=lambda c: tuple(map(str, c)))


def gbs(candidates: Sequence[C], rng: np.random.Generator | None = None) -> list[C]:
    """Algorithm 6: one behaviour per feature, all pairwise compatible (a maximum clique).

    The result covers every feature among the candidates whenever a fully compatible
    combination exists; callers that need full coverage check it (see `covers`).
    """
    ids = [c.id for c in candidates]
    if len(set(ids)) != len(ids):
        raise ValueError("candidate ids must be unique")
    cliques = maximum_cliques(compatibility_graph(candidates))
    if not cliques:
        return []
    chosen = cliques[int(rng.integers(len(cliques)))] if rng is not None and len(cliques) > 1 else cliques[0]
    by_id = {c.id: c for c in candidates}
    return sorted((by_id[str(i)] for i in chosen), key=lambda c: ids.index(c.id))


def covers(selection: Sequence[Candidate], candidates: Sequence[Candidate]) -> bool:
    """Whether `selection` has exactly one behaviour for every feature among `candidates`."""
    features = [c.feature for c in selection]
    return len(features) == len(set(features)) and set(features) == {c.feature for c in candidates}
