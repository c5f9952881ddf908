"""The mesh edge graph and surface (edge-path) distances over it: one graph for every caller.

Shapes: ``vertices (V, 3)`` float, ``faces (T, 3)`` int, ``edges (E, 2)`` int (each undirected
edge once, smaller vertex id first), graphs ``(V, V)`` sparse.

Distances are Dijkstra shortest paths along mesh edges weighted by their length, so the two sides
of a mouth slit are far apart even where they touch in space. Both the deformation regions
(:mod:`pipeline.characters.regions`) and the skinning weights (:mod:`pipeline.characters.skinning`)
measure on the graph of :func:`edge_graph`, so a vertex is equally far from a feature point for
both.

Zero-length edges (coincident vertices joined by an edge: a welded seam, a collapsed triangle)
keep the surface connected: a zero weight in a sparse graph would mean "no edge", so such an edge
weighs a tiny length (``1e-12`` of the mesh's coordinate range, at least ``1e-12``) instead. Every
other edge weighs exactly its length, and an edge from a vertex to itself (a degenerate face) is
dropped.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
from scipy.sparse.csgraph import dijkstra

__all__ = ["adjacency", "edge_graph", "edges", "graph_distances", "surface_distances"]


def edges(faces: np.ndarray) -> np.ndarray:
    """The mesh's undirected edges ``(E, 2)`` int64, each once, smaller id first, no self-loops."""
    faces = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    return e[e[:, 0] != e[:, 1]]


def edge_graph(vertices: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    """The ``(V, V)`` graph of edge lengths (upper triangle; use it as undirected).

    Parameters
    ----------
    vertices : (V, 3) array_like
    faces : (T, 3) array_like of int

    Returns
    -------
    (V, V) scipy.sparse.csr_matrix of float64
        Entry ``[i, j]`` (``i < j``) is the length of edge ``(i, j)``, floored as the module
        docstring says.
    """
    vertices = np.asarray(vertices, dtype=np.float64)
    e = edges(faces)
    length = np.linalg.norm(vertices[e[:, 0]] - vertices[e[:, 1]], axis=1)
    # Coincident vertices (welded seams) must stay connected: a zero weight means "no edge".
    length = np.maximum(length, 1e-12 * max(float(np.ptp(vertices)), 1.0))
    n = vertices.shape[0]
    return scipy.sparse.csr_matrix((length, (e[:, 0], e[:, 1])), shape=(n, n))


def graph_distances(
    graph: scipy.sparse.csr_matrix,
    sources: np.ndarray,
    *,
    min_only: bool = False,
    limit: float = np.inf,
) -> np.ndarray:
    """Shortest edge-path distances on ``graph`` from the vertex ids ``sources (S,)``.

    Parameters
    ----------
    graph : (V, V) sparse matrix
        From :func:`edge_graph`.
    sources : (S,) array_like of int
    min_only : bool
        Return the distance to the nearest source only.
    limit : float
        Paths longer than this are not followed (``inf`` beyond): bounds the search.

    Returns
    -------
    (S, V) float64 ndarray, or (V,) with ``min_only``
        ``inf`` where unreachable (or beyond ``limit``); with no sources, all ``inf``.
    """
    sources = np.asarray(sources, dtype=np.int64).ravel()
    n = graph.shape[0]
    if len(sources) == 0:
        return np.full(n, np.inf) if min_only else np.full((0, n), np.inf)
    if min_only:
        sources = np.unique(sources)
    return dijkstra(graph, directed=False, indices=sources, min_only=min_only, limit=limit)


def surface_distances(
    vertices: np.ndarray,
    faces: np.ndarray,
    sources: np.ndarray,
    *,
    min_only: bool = False,
    limit: float = np.inf,
) -> np.ndarray:
    """:func:`graph_distances` on the mesh's :func:`edge_graph` (built once per call)."""
    return graph_distances(edge_graph(vertices, faces), sources, min_only=min_only, limit=limit)


def adjacency(n_vertices: int, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    """The symmetric ``(V, V)`` int8 vertex adjacency (1 where an edge joins two vertices)."""
    e = edges(faces)
    ones = np.ones(len(e), dtype=np.int8)
    adj = scipy.sparse.coo_matrix((ones, (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    return (adj + adj.T).tocsr()
