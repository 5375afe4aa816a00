"""A tree of the database's views: templates that look alike share a node (Ulrich, Wiedemann & Steger 2012).

The rough search compares the scan with templates. Scored one by one, its cost grows
with their number: 2 592 templates for the bolt, 15 000-50 000 for a part without
symmetry. Ulrich, Wiedemann and Steger (PAMI 2012) group the views of a part into a
tree by how alike they look, and descend it: a node's view stands for the views under
it, and only the branches whose view matches are opened. The cost then grows with the
depth of the tree, the log of the number of templates.

Here the tree is built top down by k-means (`build_view_tree`): all templates are split
into `branching` groups of alike views, each group again, until a group holds no more
than `branching` templates. Views are compared as the search compares them, by their
heights over their footprints with the mean height taken out, and by the footprints
themselves (`view_features`), pooled to a small grid so that views a pixel apart at full
resolution fall together. Each inner node is shown by its medoid, the member template
nearest the group's mean. `TemplateDatabase.view_tree` builds it once (seconds for tens of
thousands of templates) and `TemplateDatabase.save` stores it (`ViewTree.parent`,
`ViewTree.medoid`); `registration.rough.tree_search` descends it.

Measured (benchmarks/locate_speed.py): with the depth error the search ranks by, the
views of a part without symmetry at the steps its budget allows (10.5 deg for the
bracket) differ too much from one another for one view to stand for a group: a node's
medoid scores 2-15 times worse than its best template, or fails the overlap test, and
the descent misses the best template in most searches. `tree_search` is therefore not
the default; a coarse score that varies slowly with the view (a plane fitted out of the
height differences, a tolerance on the outline) is what it needs first.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .store import CompactTemplates

# Pooled templates are compared on a grid of about this many pixels a side.
FEATURE_SIDE_PX = 12
# Dense templates expanded at once while the features are computed.
FEATURE_CHUNK_BYTES = 32 * 2**20
# Groups whose features spread less than this (mm, RMS) are one view: they are not split further.
SAME_VIEW_MM = 1e-6


@dataclass(frozen=True)
class TreeConfig:
    """How the view tree is built.

    Attributes
    ----------
    branching : int
        Children of an inner node at most: k of the k-means that splits it.
    iterations : int
        k-means iterations per split.
    seed : int
        Seed of the k-means initialization (k-means++); the tree is the same on every build.
    """

    branching: int = 8
    iterations: int = 15
    seed: int = 0


@dataclass(frozen=True)
class ViewTree:
    """Templates (nodes 0..K-1, the leaves) and inner nodes (K..K+N-1) grouped by how alike their views are.

    Attributes
    ----------
    parent : (K + N,) int32 ndarray
        Each node's parent; -1 for the top nodes.
    medoid : (N,) int32 ndarray
        The template that shows each inner node.
    """

    parent: np.ndarray
    medoid: np.ndarray

    @property
    def templates(self) -> int:
        return len(self.parent) - len(self.medoid)

    def __len__(self) -> int:
        return len(self.parent)

    def children(self) -> tuple[np.ndarray, np.ndarray]:
        """Every node's children as CSR arrays: node n's are ``order[start[n + 1]:start[n + 2]]``, the top
        nodes ``order[start[0]:start[1]]`` (the parent -1 shifted to 0)."""
        shifted = self.parent.astype(np.int64) + 1
        order = np.argsort(shifted, kind="stable")
        start = np.searchsorted(shifted[order], np.arange(len(self.parent) + 2))
        return order, start

    def shown_by(self, nodes: np.ndarray) -> np.ndarray:
        """The template that shows each node: a leaf itself, an inner node its medoid."""
        nodes = np.asarray(nodes, dtype=np.int64)
        k = self.templates
        return np.where(nodes < k, nodes, self.medoid[np.maximum(nodes - k, 0)]).astype(np.int64)

    def depth(self) -> int:
        """Levels from the top nodes down to the deepest template."""
        levels = np.zeros(len(self.parent), np.int64)
        for node in range(self.templates, len(self.parent)):  # an inner node comes after its parent
            p = self.parent[node]
            levels[node] = 0 if p < 0 else levels[p] + 1
        leaf_levels = np.where(self.parent[:self.templates] < 0, 0, levels[self.parent[:self.templates]] + 1)
        return int(leaf_levels.max(initial=0)) + 1

    def check(self, source: str) -> None:
        """Refuse a tree whose arrays do not make a tree of these templates (named after `source`)."""
        from .store import DatabaseError

        n, k = len(self.parent), self.templates
        inner_parents = self.parent[k:]
        bad = (k <= 0 or np.any(self.parent < -1) or np.any(self.parent >= n)
               or np.any((self.parent[:k] >= 0) & (self.parent[:k] < k))
               or np.any((inner_parents >= 0) & (inner_parents < k))
               # an inner node comes after its parent: no cycles
               or np.any((inner_parents >= 0) & (inner_parents >= np.arange(k, n)))
               or np.any(self.medoid < 0) or np.any(self.medoid >= k))
        if bad:
            raise DatabaseError(f"{source}: the view tree is not a tree of the database's templates; rebuild it")


def view_features(templates: "CompactTemplates") -> np.ndarray:
    """Each template as a vector: its heights (mean over the footprint taken out) and footprint, pooled.

    The heights are pooled by block means to about `FEATURE_SIDE_PX` a side, the
    footprint likewise (the share of each block it covers), scaled by the templates'
    typical height spread so that outline and shape weigh alike.

    Returns
    -------
    (K, 2 * p) float32 ndarray
    """
    h, w = templates.shape
    factor = max(1, int(round(max(h, w) / FEATURE_SIDE_PX)))
    hh, ww = h // factor, w // factor
    features = np.empty((len(templates), 2, hh * ww), np.float32)
    for first, depth, mask in templates.chunks(max(1, FEATURE_CHUNK_BYTES // (8 * h * w))):
        area = np.maximum(mask.sum(axis=(1, 2)), 1)
        mean = np.where(mask, depth, 0.0).sum(axis=(1, 2)) / area
        centred = np.where(mask, depth - mean[:, None, None], 0.0)
        features[first:first + len(depth), 0] = block_mean(centred, factor).reshape(len(depth), -1)
        features[first:first + len(depth), 1] = block_mean(mask.astype(np.float32), factor).reshape(len(depth), -1)
    templates.release()
    spread = float(np.median(np.sqrt(np.mean(features[:, 0] ** 2, axis=1)))) if len(features) else 1.0
    features[:, 1] *= max(spread, SAME_VIEW_MM) * 2
    return features.reshape(len(templates), -1)


def block_mean(images: np.ndarray, factor: int) -> np.ndarray:
    """(K, h, w) images averaged over `factor` x `factor` blocks; rows and columns beyond a whole block are dropped."""
    k, h, w = images.shape
    hh, ww = h // factor, w // factor
    blocks = images[:, :hh * factor, :ww * factor].reshape(k, hh, factor, ww, factor)
    return blocks.mean(axis=(2, 4), dtype=np.float32)


def build_view_tree(features: np.ndarray, config: TreeConfig | None = None) -> ViewTree:
    """Group (K, d) template features into a tree, top down by k-means (see the module's description).

    Returns
    -------
    ViewTree
    """
    from scipy.cluster.vq import kmeans2

    config = config or TreeConfig()
    k = len(features)
    parent = np.full(k, -1, np.int64)
    inner_parent: list[int] = []
    medoid: list[int] = []
    pending = [(np.arange(k), -1)]
    while pending:
        members, above = pending.pop()
        groups = split(features[members], config, len(inner_parent), kmeans2)
        if groups is None:
            parent[members] = above
            continue
        for group in groups:
            chosen = members[group]
            if len(chosen) == 1:
                parent[chosen] = above
                continue
            node = k + len(medoid)
            inner_parent.append(above)
            medoid.append(int(chosen[nearest_to_mean(features[chosen])]))
            pending.append((chosen, node))
    return ViewTree(np.concatenate([parent, np.array(inner_parent, np.int64)]).astype(np.int32),
                    np.array(medoid, np.int32))


def split(features: np.ndarray, config: TreeConfig, salt: int, kmeans2) -> list[np.ndarray] | None:
    """The groups (index arrays) k-means splits `features` into; None where they should not be split:
    no more than `branching` of them, or all one view."""
    if len(features) <= config.branching:
        return None
    spread = np.sqrt(np.mean(np.square(features - features.mean(axis=0)), dtype=np.float64))
    if spread <= SAME_VIEW_MM:
        return None
    rng = np.random.default_rng([config.seed, salt])
    with warnings.catch_warnings():  # an empty cluster is dropped below
        warnings.simplefilter("ignore")
        _, labels = kmeans2(features.astype(np.float64), config.branching, iter=config.iterations, minit="++",
                            seed=rng)
    groups = [np.flatnonzero(labels == label) for label in np.unique(labels)]
    return groups if len(groups) > 1 else None


def nearest_to_mean(features: np.ndarray) -> int:
    """Index of the row nearest the rows' mean (the group's medoid)."""
    mean = features.mean(axis=0, dtype=np.float64)
    return int(np.argmin(np.square(features - mean).sum(axis=1)))


__all__ = ["TreeConfig", "ViewTree", "build_view_tree", "view_features"]
