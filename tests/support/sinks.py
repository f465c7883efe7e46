"""The one in-memory sink the tests and benches use: an `Engine.run` sink (begin, point,
end) that keeps every point of every sweep by sweep name, and each sweep's final status."""

from __future__ import annotations


class ListSink:
    def __init__(self):
        self.points: dict[str, list] = {}
        self.status: dict[str, str] = {}

    def begin(self, plan):
        self.points[plan.name] = []

    def point(self, plan, point):
        self.points[plan.name].append(point)

    def end(self, plan, status):
        self.status[plan.name] = status

    def only(self) -> list:
        """The points of the run's one sweep (an error if it ran more or none)."""
        if len(self.points) != 1:
            raise ValueError(f"the run had {len(self.points)} sweeps "
                             f"({', '.join(self.points)}), not one")
        return next(iter(self.points.values()))
