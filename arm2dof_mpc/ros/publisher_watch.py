# Copyright 2026 The arm2dof_mpc authors
# SPDX-License-Identifier: Apache-2.0
"""
A second publisher on the topic a node consumes, noticed from the ROS graph.

sim_node normally has one command publisher (mpc_node) and mpc_node one /joint_states
publisher (sim_node, or a robot's joint_state_broadcaster). A second one (two systems in
one ROS domain, a forgotten test publisher, a second controller) mixes its messages into
the one stream the node trusts. Subscribers (a recorder, `ros2 topic echo`) are not looked
at. `PublisherWatch` (no rclpy) decides from the publishing nodes which one is expected and
which are foreign; `TopicWatch` asks the graph on its own timer, off the sample path: a
count of the publishers each check (about 20 us), their names only when the count changed
(and every tenth check).

Publishers are told apart by node (namespace + name); several endpoints of one node count
once. A node killed (SIGKILL) and started again keeps its dead endpoint in the graph until
its DDS lease runs out (Fast DDS: 20 s, measured 19.6 s), and is not a second publisher.
"""

from __future__ import annotations

from typing import Any, Iterable

from arm2dof_mpc.topics import PUBLISHER_KEYS

__all__ = ['PublisherWatch', 'TopicWatch', 'full_name', 'full_name_of', 'CHECK_PERIOD',
           'REFRESH_CHECKS']

CHECK_PERIOD = 1.0   # [s] how often a node looks at the publishers of its input
REFRESH_CHECKS = 10  # the names are read at least every this many checks (a swap of nodes)
OK, WARN = 0, 1      # DiagnosticStatus levels


# the node name rmw reports for an endpoint whose participant's node info has not arrived yet
UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'


def full_name(info: Any) -> str:
    """Return `/namespace/name` of a graph endpoint (rclpy TopicEndpointInfo)."""
    ns = info.node_namespace.rstrip('/')
    return f'{ns}/{info.node_name}'


def full_name_of(name: str | None) -> str | None:
    """Return a node name in the root namespace as `/name` (None stays None)."""
    if name is None or name.startswith('/'):
        return name
    return f'/{name}'


class PublisherWatch:
    """
    The publishing nodes of one topic: the expected one and the foreign others.

    With `expected` the expected node is fixed (the demo knows whom it started); otherwise it
    is learned: the node publishing longest, at the first look `preferred` if it is among
    them (else the first by name). Any other publishing node is foreign. `own` (the node
    itself) is never counted.
    """

    def __init__(self, topic: str, expected: str | None = None, preferred: str | None = None,
                 own: str | None = None) -> None:
        self.topic = topic
        self.fixed = expected
        self.preferred = preferred
        self.own = own
        self.expected: str | None = expected
        self.foreign: list[str] = []      # foreign publishing nodes now
        self.seen_foreign: set[str] = set()  # every foreign node seen so far
        self.events = 0                   # times a foreign node appeared
        self._since: dict[str, None] = {}  # publishing nodes, longest present first

    def update(self, nodes: Iterable[str]) -> list[tuple[str, str]]:
        """Take the publishing nodes now; return the log lines [(level, text)] of changes."""
        now = sorted(set(nodes) - {self.own})
        new = [n for n in now if n not in self._since]
        if self.preferred in new:
            new.remove(self.preferred)
            new.insert(0, self.preferred)
        for gone in [n for n in self._since if n not in now]:
            del self._since[gone]
        self._since.update(dict.fromkeys(new))
        before_expected, before = self.expected, self.foreign
        if self.fixed is None and self.expected not in now:
            self.expected = next(iter(self._since), None)
        self.foreign = [n for n in self._since if n != self.expected]
        appeared = [n for n in self.foreign if n not in before]
        left = [n for n in before if n not in self.foreign and n != self.expected]
        self.events += len(appeared)
        self.seen_foreign.update(appeared)
        lines = []
        if self.expected != before_expected and self.fixed is None:
            lines.append(('info', self._adopted(before_expected)))
        if appeared:
            lines.append(('warn', f'second publisher on {self.topic}: {", ".join(appeared)} '
                                  f'besides {self.expected} ({len(self.foreign) + 1} publishers '
                                  f'now, {self.events} foreign so far); its messages arrive '
                                  'here too (two systems in one ROS domain?)'))
        if left:
            still = (f'still foreign: {", ".join(self.foreign)}' if self.foreign
                     else f'{self.expected or "nobody"} is the only publisher again')
            lines.append(('info', f'{", ".join(left)} stopped publishing on {self.topic}; '
                                  f'{still}'))
        return lines

    def _adopted(self, before: str | None) -> str:
        if before is None:
            return f'publisher of {self.topic}: {self.expected}'
        if self.expected is None:
            return f'{before} no longer publishes on {self.topic}; no publisher'
        return f'{before} no longer publishes on {self.topic}; expecting {self.expected}'

    def values(self) -> dict[str, Any]:
        """Return the diagnostics values: the expected node and the foreign counts."""
        return dict(zip(PUBLISHER_KEYS, (self.expected or '', len(self.foreign), self.events)))

    def status(self, level: int, message: str) -> tuple[int, str]:
        """Return a (level, message) pair raised to WARN while a foreign node publishes."""
        if not self.foreign:
            return level, message
        problem = (f'second publisher on {self.topic}: {", ".join(self.foreign)} besides '
                   f'{self.expected}')
        return max(level, WARN), problem if level == OK else f'{message}; {problem}'


class TopicWatch:
    """
    Watch the publishers of a subscription's topic from the graph, on a timer of its own.

    `preferred` is the node name (no namespace) of the usual counterpart, looked for in this
    node's namespace. `period` None: no timer (the owner calls `check`, e.g. by an IdleTask).
    """

    def __init__(self, node: Any, subscription: Any, preferred: str | None = None,
                 period: float | None = CHECK_PERIOD) -> None:
        self.node = node
        self.topic = subscription.topic_name  # as resolved and remapped
        ns = node.get_namespace().rstrip('/')
        self.watch = PublisherWatch(  # the counterpart is expected in this node's namespace
            self.topic, preferred=None if preferred is None else f'{ns}/{preferred}',
            own=node.get_fully_qualified_name())
        self._count: int | None = None
        self._checks = 0
        self._unresolved = 0   # checks in a row that found a publisher without its node name
        self.timer = node.create_timer(period, self.check) if period is not None else None

    def check(self) -> None:
        """Count the publishers; read their nodes when the count changed; log what changed."""
        count = self.node.count_publishers(self.topic)
        self._checks += 1
        if count == self._count and self._checks % REFRESH_CHECKS:
            return
        self._count = count
        names = [full_name(i) for i in self.node.get_publishers_info_by_topic(self.topic)]
        if any(UNKNOWN_NODE in n for n in names) and self._unresolved < REFRESH_CHECKS:
            # discovery has the endpoint but not yet its node's name (a loaded machine):
            # look again at the next check instead of reporting a nameless publisher
            self._unresolved += 1
            self._count = None
            return
        self._unresolved = 0
        log = self.node.get_logger()
        for level, text in self.watch.update(names):
            # one call site per severity: rclpy refuses a site whose severity changes
            if level == 'warn':
                log.warning(text)
            else:
                log.info(text)

    def values(self) -> dict[str, Any]:
        """Return the diagnostics values, keyed by PUBLISHER_KEYS."""
        return self.watch.values()

    def status(self, level: int, message: str) -> tuple[int, str]:
        """Return the node's status raised to WARN while a foreign node publishes."""
        return self.watch.status(level, message)
