"""The feeder graph: each inverter's nearest three-phase node.

A deployed (per-inverter) agent observes the voltages of the nearest bus at which all three
phases can be measured, so that it sees a voltage imbalance (paper, "Conclusion": the policy
on each inverter with only local measurements, "nearest three-phase node"). "Nearest" is the
fewest branches (lines, transformers) on the feeder graph; a three-phase bus is its own
nearest node. On a radial feeder the node of a single-phase lateral is where it leaves the
three-phase trunk. Ties (equally many branches both ways) go to the bus fewer branches from
the substation, then to the smaller name, so the mapping is a pure function of the graph.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence

__all__ = ["hops_from", "nearest_nodes"]


def _adjacency(edges: Iterable[tuple[str, str]]) -> dict[str, set[str]]:
    adj: dict[str, set[str]] = {}
    for a, b in edges:
        adj.setdefault(a, set()).add(b)
        adj.setdefault(b, set()).add(a)
    return adj


def hops_from(edges: Iterable[tuple[str, str]], root: str) -> dict[str, int]:
    """Branches from ``root`` to every bus it reaches (breadth-first search)."""
    return _hops(_adjacency(edges), root)


def _hops(adj: dict[str, set[str]], root: str) -> dict[str, int]:
    depth = {root: 0}
    queue = deque([root])
    while queue:
        bus = queue.popleft()
        for nxt in sorted(adj.get(bus, ())):
            if nxt not in depth:
                depth[nxt] = depth[bus] + 1
                queue.append(nxt)
    return depth


def nearest_nodes(
    edges: Sequence[tuple[str, str]], targets: Sequence[str], buses: Sequence[str], *, root: str
) -> list[str]:
    """For each bus of ``buses``, the nearest bus of ``targets`` on the graph ``edges``
    (ties: see the module docstring); ``root`` is the substation bus.

    Raises ValueError naming the first bus no target can be reached from.
    """
    if not targets:
        raise ValueError("no three-phase bus to map the inverters to")
    adj = _adjacency(edges)
    depth = _hops(adj, root)
    # A multi-source breadth-first search started from the targets in order of preference
    # labels every bus with its nearest target, the preferred one on a tie.
    order = sorted(set(targets), key=lambda b: (depth.get(b, len(depth)), b))
    owner = {b: b for b in order}
    queue = deque(order)
    while queue:
        bus = queue.popleft()
        for nxt in sorted(adj.get(bus, ())):
            if nxt not in owner:
                owner[nxt] = owner[bus]
                queue.append(nxt)
    missing = [b for b in buses if b not in owner]
    if missing:
        raise ValueError(f"bus {missing[0]!r} is not connected to any three-phase bus")
    return [owner[b] for b in buses]
