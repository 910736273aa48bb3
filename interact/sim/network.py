"""Declarative road networks, built into SUMO ``.net.xml`` files with netconvert.

A ``NetworkSpec`` lists nodes, edges and (optionally) explicit lane connections in SUMO's plain-XML
vocabulary; ``build_network`` writes ``<name>.nod.xml`` / ``.edg.xml`` / ``.con.xml`` and runs the
netconvert binary shipped in the ``eclipse-sumo`` wheel (``sumo.SUMO_HOME/bin/netconvert``; no system
SUMO, no hand-set SUMO_HOME). Coordinates are metres in the map frame; netconvert runs with
``--offset.disable-normalization`` so the net keeps them (by default it would shift the network to
start at the origin).

SUMO facts relied on:

* Lane index 0 is the rightmost lane of an edge (right-hand traffic, netconvert's default).
* ``spreadType="right"`` (the default) puts all lanes to the right of the edge's geometry line, so
  two opposite edges between the same nodes lie side by side with the line between them as the
  centre marking; ``"center"`` centres the lanes on the line.
* Once a connection file names connections *from* an edge, netconvert uses only those for that edge
  and guesses the rest of the network. A lane without an outgoing connection ends there (lane drop).
* ``disallow="all"`` closes a lane: netconvert builds no connections to or from it. A lane that disallows only
  some classes (``"passenger"``: SUMO's default car class) keeps its connections for the others, so it stays in
  the lane graph while SUMO's cars change out of it before it starts.
* At a ``priority`` node the edges with the highest ``priority`` attribute form the main road; a left turn from
  the main road yields to the oncoming main-road traffic. At a ``traffic_light`` node netconvert's default
  program gives a left turn without its own lane a yielding green (``g``) while the oncoming traffic has green.
* ``--opposites.guess`` writes ``<neigh>`` elements pairing the innermost lanes of two-way roads.
* The net file starts with a comment holding the generation time and the absolute input paths; it is
  stripped so that the same spec gives the same bytes.
"""

from __future__ import annotations

import math
import os
import re
import subprocess
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import sumo

NODE_TYPES = ("priority", "traffic_light", "dead_end")
URBAN_JUNCTION_RADIUS = 8.0
"""Turning radius [m] at the urban networks' junctions (netconvert's default of 4 m makes turns so tight that a
car tracking the connector's centreline sweeps its corners past the lane border)."""
URBAN_OPTIONS = ("--default.junctions.radius", repr(URBAN_JUNCTION_RADIUS))
"""netconvert options of the urban junction networks (``NetworkSpec.options``)."""
SPREAD_TYPES = ("right", "center", "roadCenter")

NETCONVERT_OPTIONS = (
    "--no-turnarounds", "true",
    "--junctions.corner-detail", "5",  # rounded junction shapes (polygons for the drivable area)
    "--offset.disable-normalization", "true",
    "--opposites.guess", "true",
    "--lefthand", "false",
    "--no-warnings", "true",  # warnings go to stderr too; only errors should reach NetconvertError
)


class NetconvertError(ValueError):
    """netconvert rejected a spec. ``field`` names the offending spec field where the message allows
    (e.g. ``edges['e1'].to_node``), else ``spec``; ``stderr`` is netconvert's full error output."""

    def __init__(self, field: str, message: str, stderr: str):
        super().__init__(f"{field}: {message}")
        self.field = field
        self.stderr = stderr


@dataclass(frozen=True)
class NodeSpec:
    """A junction or road end at ``x, y`` [m]; ``type`` is a SUMO node type from ``NODE_TYPES``."""

    id: str
    x: float
    y: float
    type: str = "priority"

    def __post_init__(self) -> None:
        if self.type not in NODE_TYPES:
            raise ValueError(f"nodes[{self.id!r}].type: {self.type!r} is not one of {NODE_TYPES}")


@dataclass(frozen=True)
class EdgeSpec:
    """A one-way road from ``from_node`` to ``to_node`` with ``num_lanes`` lanes of ``lane_width`` [m]
    and ``speed`` [m/s]. ``shape`` are intermediate geometry points (x, y) [m] between the two nodes
    (empty: straight). ``disallow`` pairs a lane index with SUMO vehicle classes it bans (``"all"``
    closes the lane). ``priority``: SUMO's road priority at ``priority`` nodes (None: netconvert's default).
    SUMO lane ids are ``f"{id}_{index}"``."""

    id: str
    from_node: str
    to_node: str
    num_lanes: int = 1
    lane_width: float = 3.5
    speed: float = 13.89
    shape: tuple[tuple[float, float], ...] = ()
    disallow: tuple[tuple[int, str], ...] = ()
    spread_type: str = "right"
    priority: int | None = None

    def __post_init__(self) -> None:
        f = f"edges[{self.id!r}]"
        if self.num_lanes < 1:
            raise ValueError(f"{f}.num_lanes: {self.num_lanes} must be >= 1")
        if not (self.lane_width > 0 and math.isfinite(self.lane_width)):
            raise ValueError(f"{f}.lane_width: {self.lane_width} must be a positive number [m]")
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"{f}.speed: {self.speed} must be a positive number [m/s]")
        if self.spread_type not in SPREAD_TYPES:
            raise ValueError(f"{f}.spread_type: {self.spread_type!r} is not one of {SPREAD_TYPES}")
        for index, _ in self.disallow:
            if not 0 <= index < self.num_lanes:
                raise ValueError(f"{f}.disallow: lane index {index} is not in [0, {self.num_lanes})")

    def lane_id(self, index: int) -> str:
        return f"{self.id}_{index}"


@dataclass(frozen=True)
class ConnectionSpec:
    """Lane ``from_lane`` of edge ``from_edge`` continues into lane ``to_lane`` of ``to_edge``."""

    from_edge: str
    to_edge: str
    from_lane: int
    to_lane: int


@dataclass(frozen=True)
class NetworkSpec:
    """A whole network; ``name`` names the output files (``<name>.net.xml``); ``options`` are netconvert options
    added to ``NETCONVERT_OPTIONS`` (e.g. traffic-light timing)."""

    name: str
    nodes: tuple[NodeSpec, ...]
    edges: tuple[EdgeSpec, ...]
    connections: tuple[ConnectionSpec, ...] = ()
    options: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", self.name):
            raise ValueError(f"name: {self.name!r} must be a plain file name")
        for kind, items in (("nodes", self.nodes), ("edges", self.edges)):
            ids = [item.id for item in items]
            dup = next((i for i in ids if ids.count(i) > 1), None)
            if dup is not None:
                raise ValueError(f"{kind}[{dup!r}]: duplicate id")


def _num(v: float) -> str:
    return repr(float(v))


def _nodes_xml(spec: NetworkSpec) -> str:
    rows = [
        f'    <node id={quoteattr(n.id)} x="{_num(n.x)}" y="{_num(n.y)}" type="{n.type}"/>' for n in spec.nodes
    ]
    return "<nodes>\n" + "\n".join(rows) + "\n</nodes>\n"


def _edges_xml(spec: NetworkSpec) -> str:
    rows = []
    for e in spec.edges:
        attrs = (
            f"id={quoteattr(e.id)} from={quoteattr(e.from_node)} to={quoteattr(e.to_node)} "
            f'numLanes="{e.num_lanes}" speed="{_num(e.speed)}" width="{_num(e.lane_width)}" '
            f'spreadType="{e.spread_type}"'
        )
        if e.priority is not None:
            attrs += f' priority="{e.priority}"'
        if e.shape:
            # SUMO edge shapes run from the from-node to the to-node inclusive.
            nodes = {n.id: n for n in spec.nodes}
            ends = [(nodes[k].x, nodes[k].y) for k in (e.from_node, e.to_node) if k in nodes]
            pts = [ends[0], *e.shape, ends[-1]] if len(ends) == 2 else list(e.shape)
            attrs += ' shape="' + " ".join(f"{_num(x)},{_num(y)}" for x, y in pts) + '"'
        if not e.disallow:
            rows.append(f"    <edge {attrs}/>")
            continue
        rows.append(f"    <edge {attrs}>")
        rows.extend(f'        <lane index="{i}" disallow={quoteattr(v)}/>' for i, v in sorted(e.disallow))
        rows.append("    </edge>")
    return "<edges>\n" + "\n".join(rows) + "\n</edges>\n"


def _connections_xml(spec: NetworkSpec) -> str:
    rows = [
        f"    <connection from={quoteattr(c.from_edge)} to={quoteattr(c.to_edge)} "
        f'fromLane="{c.from_lane}" toLane="{c.to_lane}"/>'
        for c in spec.connections
    ]
    return "<connections>\n" + "\n".join(rows) + "\n</connections>\n"


def netconvert_binary() -> Path:
    """The netconvert executable of the installed ``eclipse-sumo`` package."""
    path = Path(sumo.SUMO_HOME) / "bin" / "netconvert"
    if not path.is_file():
        raise FileNotFoundError(f"netconvert not found at {path} (is eclipse-sumo installed?)")
    return path


def _error_field(message: str, spec: NetworkSpec) -> str:
    """Map a netconvert error message onto the spec field it is about (``spec`` when unknown)."""
    m = re.search(r"[Ee]dge'?s? '([^']+)' (from|to)-node", message)
    if m:
        return f"edges[{m.group(1)!r}].{m.group(2)}_node"
    quoted = re.findall(r"'([^']+)'", message)
    if "connection" in message.lower():
        # e.g. "The connection-destination edge 'x' is not known." or
        # "Could not insert connection between 'a' and 'b' after build."
        attr = ".to_edge" if "destination" in message else ".from_edge" if "source" in message else ""
        hits = [i for i, c in enumerate(spec.connections) if {c.from_edge, c.to_edge} & set(quoted)]
        if hits:
            return f"connections[{', '.join(map(str, hits))}]{attr if len(hits) == 1 else ''}"
    for kind, items in (("edges", spec.edges), ("nodes", spec.nodes)):
        ids = {item.id for item in items}
        hit = next((q for q in quoted if q in ids), None)
        if hit is not None:
            return f"{kind}[{hit!r}]"
    return "spec"


_HEADER = re.compile(r"<!-- generated on .*?-->\s*", re.DOTALL)


def build_network(spec: NetworkSpec, out_dir: str | Path) -> Path:
    """Write the plain-XML files of ``spec`` into ``out_dir`` and run netconvert on them.

    Returns ``<out_dir>/<name>.net.xml``. Deterministic: the same spec gives the same bytes. Raises
    ``NetconvertError`` (naming the spec field where netconvert's message allows) when it fails.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    files = {"node-files": _nodes_xml(spec), "edge-files": _edges_xml(spec)}
    if spec.connections:
        files["connection-files"] = _connections_xml(spec)
    suffix = {"node-files": "nod", "edge-files": "edg", "connection-files": "con"}
    args: list[str] = [str(netconvert_binary())]
    for option, text in files.items():
        path = out / f"{spec.name}.{suffix[option]}.xml"
        path.write_text(text, encoding="utf-8")
        args += [f"--{option}", path.name]
    net_path = out / f"{spec.name}.net.xml"
    tmp_path = out / f"{spec.name}.net.xml.tmp"
    args += [*NETCONVERT_OPTIONS, *spec.options, "--output-file", tmp_path.name]
    # SUMO_HOME from the package gives netconvert its XML schemas and type maps.
    env = {**os.environ, "SUMO_HOME": str(sumo.SUMO_HOME)}
    proc = subprocess.run(args, cwd=out, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        tmp_path.unlink(missing_ok=True)
        errors = [ln[len("Error: "):] for ln in proc.stderr.splitlines() if ln.startswith("Error: ")]
        message = errors[0] if errors else (proc.stderr.strip() or f"netconvert exited with {proc.returncode}")
        raise NetconvertError(_error_field(message, spec), message, proc.stderr)
    text = _HEADER.sub("", tmp_path.read_text(encoding="utf-8"), count=1)
    net_path.write_text(text, encoding="utf-8")
    tmp_path.unlink()
    return net_path


# ---------------------------------------------------------------------------------------------- builders


def lane_drop_highway(
    lanes_before: int = 3, lanes_after: int = 2, length_before: float = 300.0, length_after: float = 300.0,
    lane_width: float = 3.5, speed: float = 30.0, name: str = "lane_drop",
) -> NetworkSpec:
    """Straight highway along +x from (0, 0): edge ``before`` with ``lanes_before`` lanes, then edge
    ``after`` with ``lanes_after``. The rightmost ``lanes_before - lanes_after`` lanes of ``before``
    end at node ``drop`` (no successor); lane ``i`` of the others continues into lane
    ``i - dropped``."""
    if not 1 <= lanes_after < lanes_before:
        raise ValueError(f"lanes_after: {lanes_after} must be in [1, lanes_before={lanes_before})")
    dropped = lanes_before - lanes_after
    x1 = length_before
    return NetworkSpec(
        name,
        nodes=(NodeSpec("start", 0.0, 0.0), NodeSpec("drop", x1, 0.0), NodeSpec("end", x1 + length_after, 0.0)),
        edges=(
            EdgeSpec("before", "start", "drop", lanes_before, lane_width, speed),
            EdgeSpec("after", "drop", "end", lanes_after, lane_width, speed),
        ),
        connections=tuple(ConnectionSpec("before", "after", i, i - dropped) for i in range(dropped, lanes_before)),
    )


def on_ramp_highway(
    main_lanes: int = 2, length_before: float = 250.0, merge_length: float = 200.0, length_after: float = 250.0,
    ramp_length: float = 150.0, ramp_angle_deg: float = 10.0, lane_width: float = 3.5, speed: float = 30.0,
    ramp_speed: float = 20.0, name: str = "on_ramp",
) -> NetworkSpec:
    """Highway along +x with a one-lane on-ramp joining from the right at node ``merge``.

    Edges: ``main_in`` (``main_lanes``) and ``ramp`` (1 lane, approaching at ``ramp_angle_deg`` from
    below) feed ``merge_lane`` (``main_lanes + 1``: the ramp continues as its rightmost lane, an
    acceleration lane), which ends at node ``merge_end``; ``main_out`` has ``main_lanes`` again, so
    the ramp traffic must change left within ``merge_length``."""
    x1, x2 = length_before, length_before + merge_length
    a = math.radians(ramp_angle_deg)
    # The ramp's edge line meets the merge edge's right border, so its lane lines up with lane 0.
    rx, ry = x1 - ramp_length * math.cos(a), -main_lanes * lane_width - ramp_length * math.sin(a)
    return NetworkSpec(
        name,
        nodes=(
            NodeSpec("start", 0.0, 0.0), NodeSpec("ramp_start", rx, ry), NodeSpec("merge", x1, 0.0),
            NodeSpec("merge_end", x2, 0.0), NodeSpec("end", x2 + length_after, 0.0),
        ),
        edges=(
            EdgeSpec("main_in", "start", "merge", main_lanes, lane_width, speed),
            EdgeSpec("ramp", "ramp_start", "merge", 1, lane_width, ramp_speed,
                     shape=((x1 - 20.0, -main_lanes * lane_width),)),
            EdgeSpec("merge_lane", "merge", "merge_end", main_lanes + 1, lane_width, speed),
            EdgeSpec("main_out", "merge_end", "end", main_lanes, lane_width, speed),
        ),
        connections=(
            ConnectionSpec("ramp", "merge_lane", 0, 0),
            *(ConnectionSpec("main_in", "merge_lane", i, i + 1) for i in range(main_lanes)),
            *(ConnectionSpec("merge_lane", "main_out", i + 1, i) for i in range(main_lanes)),
        ),
    )


def two_way_road(
    length: float = 400.0, lane_width: float = 3.5, speed: float = 13.89, name: str = "two_way",
) -> NetworkSpec:
    """Straight road along +x with one lane each way: ``east`` (west to east, lane ``east_0``) and
    ``west`` (lane ``west_0``) side by side, each the other's opposite lane (overtaking)."""
    return NetworkSpec(
        name,
        nodes=(NodeSpec("w", 0.0, 0.0, "dead_end"), NodeSpec("e", length, 0.0, "dead_end")),
        edges=(EdgeSpec("east", "w", "e", 1, lane_width, speed), EdgeSpec("west", "e", "w", 1, lane_width, speed)),
    )


ARMS = {"n": (0.0, 1.0), "e": (1.0, 0.0), "s": (0.0, -1.0), "w": (-1.0, 0.0)}


def four_way_junction(
    arm_length: float = 150.0, lanes: int = 1, lane_width: float = 3.5, speed: float = 13.89,
    name: str = "junction", node_type: str = "traffic_light", major_arms: tuple[str, ...] = (),
    options: tuple[str, ...] = (),
) -> NetworkSpec:
    """Junction ``c`` of ``node_type`` at the origin with four two-way arms ``n, e, s, w`` of
    ``arm_length`` [m] and ``lanes`` lanes per direction. Edge ``f"{arm}_in"`` drives towards the
    junction, ``f"{arm}_out"`` away from it; netconvert guesses the turns (no U-turns). The edges of
    ``major_arms`` get priority 2, the others 1 (the main road of a ``priority`` node). ``options``: extra
    netconvert options (e.g. ``URBAN_OPTIONS``)."""
    nodes = [NodeSpec("c", 0.0, 0.0, node_type)]
    edges = []
    for arm, (dx, dy) in ARMS.items():
        priority = (2 if arm in major_arms else 1) if major_arms else None
        nodes.append(NodeSpec(arm, dx * arm_length, dy * arm_length, "dead_end"))
        edges.append(EdgeSpec(f"{arm}_in", arm, "c", lanes, lane_width, speed, priority=priority))
        edges.append(EdgeSpec(f"{arm}_out", "c", arm, lanes, lane_width, speed, priority=priority))
    return NetworkSpec(name, nodes=tuple(nodes), edges=tuple(edges), options=options)


CAR_CLASS = "passenger"
"""SUMO's vehicle class of its default vehicle type, which every SUMO car of the benchmark copies."""


def work_zone_road(
    lanes: int = 2, length_before: float = 150.0, zone_length: float = 60.0, length_after: float = 200.0,
    closed_lane: int = 0, lane_width: float = 3.5, speed: float = 13.89, name: str = "work_zone",
) -> NetworkSpec:
    """Straight one-way road along +x from (0, 0) with ``lanes`` lanes: edges ``before``, ``zone`` (length
    ``zone_length`` [m], lane ``closed_lane`` closed to SUMO's cars, ``CAR_CLASS``, but still in the lane graph:
    the cones that close it are scene objects) and ``after``; lane ``i`` continues into lane ``i``."""
    x1, x2 = length_before, length_before + zone_length
    return NetworkSpec(
        name,
        nodes=(NodeSpec("start", 0.0, 0.0), NodeSpec("zone_start", x1, 0.0), NodeSpec("zone_end", x2, 0.0),
               NodeSpec("end", x2 + length_after, 0.0)),
        edges=(
            EdgeSpec("before", "start", "zone_start", lanes, lane_width, speed),
            EdgeSpec("zone", "zone_start", "zone_end", lanes, lane_width, speed, disallow=((closed_lane, CAR_CLASS),)),
            EdgeSpec("after", "zone_end", "end", lanes, lane_width, speed),
        ),
        connections=tuple(ConnectionSpec(a, b, i, i) for a, b in (("before", "zone"), ("zone", "after"))
                          for i in range(lanes)),
    )


def grid_node(i: int, j: int) -> str:
    """Node id of grid column ``i``, row ``j`` (``urban_grid``)."""
    return f"j{i}{j}"


def urban_grid(
    columns: int = 2, rows: int = 2, spacing: float = 100.0, lanes: int = 1, lane_width: float = 3.5,
    speed: float = 13.89, cycle: int = 40, name: str = "grid",
) -> NetworkSpec:
    """An urban grid of ``columns`` x ``rows`` four-way traffic-light junctions ``grid_node(i, j)``, i in 1 ..
    ``columns``, j in 1 .. ``rows``, at (i, j) * ``spacing`` [m]: every row and column is a two-way street of
    ``lanes`` lanes per direction (edge ``f"{a}_{b}"`` from node ``a`` to ``b``) running one block past the outer
    junctions to a dead end (i or j = 0 or ``columns`` / ``rows`` + 1). No corners: netconvert rounds a two-street
    corner with the lane's own tiny radius, which no car can follow. The traffic lights run a ``cycle`` [s] program
    (netconvert's default of 90 s would leave a 15 s scenario at one red light); turning radius
    ``URBAN_JUNCTION_RADIUS``; no U-turns."""
    if columns < 1 or rows < 1:
        raise ValueError(f"columns, rows: {columns} x {rows} must both be >= 1")
    nodes, edges = [], []
    for i in range(columns + 2):
        for j in range(rows + 2):
            inner_i, inner_j = 1 <= i <= columns, 1 <= j <= rows
            if not (inner_i or inner_j):
                continue  # a corner of the bounding box: no street reaches it
            kind = "traffic_light" if inner_i and inner_j else "dead_end"
            nodes.append(NodeSpec(grid_node(i, j), i * spacing, j * spacing, kind))
            for di, dj in ((1, 0), (0, 1)):
                # Streets run along the inner rows (j inner) and inner columns (i inner).
                if (di and inner_j and i + 1 <= columns + 1) or (dj and inner_i and j + 1 <= rows + 1):
                    a, b = grid_node(i, j), grid_node(i + di, j + dj)
                    edges.append(EdgeSpec(f"{a}_{b}", a, b, lanes, lane_width, speed))
                    edges.append(EdgeSpec(f"{b}_{a}", b, a, lanes, lane_width, speed))
    return NetworkSpec(name, nodes=tuple(nodes), edges=tuple(edges),
                       options=("--tls.cycle.time", str(cycle), *URBAN_OPTIONS))
