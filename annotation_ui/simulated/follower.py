"""The simulated follower: a labelled stand-in that walks follow tasks through the app's step API.

It is handed the ground-truth route by the harness (``runner.app_oracle``, never
by the page) and walks it with noise: wrong turns at crossings, usually noticed
and walked back from, sometimes not, and early stops. It arrives on the
``simulated`` platform, like the rest of the simulated crowd, so every walk it
stores says ``source = simulated``.
"""

from __future__ import annotations

import heapq
import json
import random
import re
import time
from dataclasses import dataclass
from pathlib import Path

from ..navigation import RegionGraph
from .client import CrowdHTTPError, SimWorker, find_form, parse_page

_FOLLOW_DATA_RE = re.compile(r'<script type="application/json" id="follow-data">(.*?)</script>', re.S)


@dataclass
class _Walk:
    """Where one walk stands: the gold route, how far along it, and how lost."""

    gold: list[int]
    rng: random.Random
    node: int
    heading: float
    log: dict  # assignment id, actions, wrong turns, how it stopped
    prev_node: int | None = None
    progress: int = 0  # index in gold of the last route node reached
    wander: int = 0  # steps still to walk on before noticing a wrong turn
    lost: int | None = None  # steps left for a walker who never notices
    walked: float = 0.0


class SimFollower(SimWorker):
    """A labelled stand-in follower: walks follow tasks through the app's step API, as follow.js does.

    It is *not* a model of reading: it is handed the ground-truth route by
    ``oracle(assignment_id) -> (gold nodes, start heading)`` (the harness reads it
    from the app's database; the page never shows it) and walks it with noise,
    so that the Human row, the flags and the export have something to work on:

    - at a crossing it takes a wrong road with probability ``p_wrong``, walks on
      for 1-3 more steps before noticing, then heads back to the route along the
      shortest path and carries on; with probability ``p_lost`` it never notices,
      wanders on (straight on mostly, a random road at crossings) and stops
      somewhere after 5-60 steps, unless the budget ends the walk first;
    - near the goal it stops up to two nodes early with probability ``p_early``;
    - the app's budget ends a walk that strays too far.

    It keeps its own copy of where it stands (the same ``navigation`` step as the
    server) and checks it against the distance the app reports after every step.
    It arrives on the ``simulated`` platform, so every walk is stored ``source = simulated``.
    """

    def __init__(self, base_url: str, worker_id: str, *, seed: int, graph_dir: str | Path, oracle,
                 p_wrong: float = 0.12, p_lost: float = 0.2, p_early: float = 0.1, **kw):
        super().__init__(base_url, worker_id, seed=seed, graph_dir=graph_dir, **kw)
        # The graph the app walks: the environment graph beside graph_dir (panos/env/) when there is one.
        self.graph = RegionGraph.read(graph_dir)
        self.oracle = oracle
        self.p_wrong, self.p_lost, self.p_early = p_wrong, p_lost, p_early
        self.stored.setdefault("follow", [])
        self.walks: list[dict] = []  # per walk: assignment, actions, wrong turns, outcome

    def _action_to(self, node: int, heading: float, target: int | None) -> int:
        """The action a person would press to take the road to ``target``: the one pointing along it."""
        bearing = next((b for v, b in self.graph.roads(node) if v == target), None)
        if bearing is None:
            return 0
        rel = (bearing - heading) % 360.0
        for a in sorted(range(8), key=lambda i: abs((i * 45.0 - rel + 180.0) % 360.0 - 180.0)):
            if self.graph.step(node, heading, a).node == target:
                return a
        return 0

    def _back_to_route(self, node: int, gold: list[int], progress: int) -> int | None:
        """The next node on a shortest path from ``node`` back to the route, at or after ``progress``."""

        targets = {n: i for i, n in enumerate(gold) if i >= progress}
        dist, prev, heap = {node: 0.0}, {}, [(0.0, node)]
        while heap:
            d, u = heapq.heappop(heap)
            if u in targets and u != node:
                hop = u
                while prev.get(hop) != node:
                    hop = prev[hop]
                return hop
            if d > dist.get(u, float("inf")) or d > 2000:
                continue
            for v, _, length_m in self.graph.graph.out_edges(u):
                nd = d + length_m
                if nd < dist.get(v, float("inf")):
                    dist[v], prev[v] = nd, u
                    heapq.heappush(heap, (nd, v))
        return None

    def _open_task(self) -> tuple[str, dict, dict] | None:
        """Take the next follow task: its path, the page's walk state and its form fields; None when none is left."""
        with self.turn():
            r = self.request("GET", self._w("follow/next"), label="next")
        if r.status == 200:
            return None
        self._expect(r, 302, 303, what="asking for directions to follow")
        path = r.location or ""
        if "/follow/" not in path:
            return None
        page = self._expect(self.request("GET", path, label="follow_page"), 200, what="the follow page")
        m = _FOLLOW_DATA_RE.search(page.text)
        f = find_form(parse_page(page.text), form_id="follow-form")
        if not m or f is None:
            msg = f"Simulated follower {self.worker_id}: the follow page has no walk data or form."
            raise CrowdHTTPError(msg)
        return path, json.loads(m.group(1)), dict(f["fields"])

    def _choose_action(self, w: _Walk) -> int:
        """The action this stand-in presses next: on the route, off it on purpose, lost, or heading back."""
        if w.lost is None and w.node in w.gold[w.progress:]:
            w.progress = w.gold.index(w.node, w.progress)
            on_route = True
        else:
            on_route = False
        left = len(w.gold) - 1 - w.progress
        if w.lost is not None:  # never noticed the wrong turn
            w.lost -= 1
            roads = self.graph.roads(w.node)
            ahead = [v for v, _ in roads if v != w.prev_node]
            return 8 if w.lost <= 0 else self._action_to(
                w.node, w.heading, w.rng.choice(ahead) if len(roads) >= 3 and ahead else None)
        if on_route and (left == 0 or (left <= 2 and w.rng.random() < self.p_early / 2)):
            return 8
        if on_route:
            return self._action_to(w.node, w.heading, self._maybe_stray(w, w.gold[w.progress + 1]))
        if w.wander > 0:
            w.wander -= 1
            return 0
        return self._action_to(w.node, w.heading, self._back_to_route(w.node, w.gold, w.progress))

    def _maybe_stray(self, w: _Walk, target: int) -> int:
        """At a crossing, take a wrong road with probability ``p_wrong`` (and, sometimes, get lost); return the road."""
        roads = [v for v, _ in self.graph.roads(w.node)]
        if len(roads) >= 3 and w.rng.random() < self.p_wrong:
            others = [v for v in roads if v not in (target, w.prev_node)]
            if others:
                target = w.rng.choice(others)
                w.wander = w.rng.randint(1, 3)
                w.log["wrong_turns"] += 1
                if w.rng.random() < self.p_lost:
                    w.lost = w.rng.randint(5, 60)
        return target

    def follow_task(self) -> str:
        """Walk one follow task; return ``"stored"``, ``"none"`` (nothing left) or ``"lost"``."""
        opened = self._open_task()
        if opened is None:
            return "none"
        path, state, fields = opened
        aid = path.rstrip("/").rsplit("/", 1)[-1]
        gold, heading = self.oracle(aid)
        # Seeded by the route, not the (random) assignment id: the same crowd walks the same way.
        rng = random.Random(f"sim-follow:{self.seed}:{self.worker_id}:{gold[0]}:{gold[-1]}:{len(gold)}")
        w = _Walk(gold=gold, rng=rng, node=gold[0], heading=heading,
                  log={"assignment_id": aid, "actions": [], "wrong_turns": 0})
        while True:
            if self.fetch_media and state.get("image"):
                self._media(state["image"])
            action = self._choose_action(w)
            self.think("step")
            form = dict(fields, action=str(action), step_no=str(state["step_no"]),
                        client_ts_ms=str(int(time.time() * 1000)), view_drags=str(rng.randint(0, 3)))
            resp = self.request("POST", path + "/step", form=form, label="follow_step",
                                headers={"Accept": "application/json"})
            if resp.status == 409:
                return "lost"
            self._expect(resp, 200, what="a follow step")
            data = json.loads(resp.text)
            w.log["actions"].append(action)
            if data.get("done"):
                self.request("GET", data["redirect"], label="home")
                w.log["stopped_by"] = data.get("stopped_by")
                self.walks.append(w.log)
                self.stored["follow"].append(aid)
                return "stored"
            move = self.graph.step(w.node, w.heading, action)
            w.prev_node, w.node, w.heading = w.node, move.node, move.heading_deg
            w.walked += move.length_m
            if abs(w.walked - float(data["walked_m"])) > 1.0:
                msg = (f"Simulated follower {self.worker_id}: the app says {data['walked_m']} m walked, "
                       f"its own count {w.walked:.1f} m; the two graphs differ.")
                raise CrowdHTTPError(msg)
            state = data
