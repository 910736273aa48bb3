"""SUMO networks built with netconvert and their extraction into the planner's RoadMap."""

from dataclasses import replace

import numpy as np
import pytest

from interact.core.geometry import interpolate_polyline, points_in_polygon, wrap_angle
from interact.core.roadmap import LaneKind
from interact.core.types import Agents, EgoState, Route, Scene
from interact.core.validation import validate_map
from interact.planning.cem import CEMConfig
from interact.planning.interact_planner import InteractConfig, InteractPlanner
from interact.sim.network import (
    ConnectionSpec,
    EdgeSpec,
    NetconvertError,
    NetworkSpec,
    NodeSpec,
    build_network,
    four_way_junction,
    lane_drop_highway,
    on_ramp_highway,
    two_way_road,
    urban_grid,
    work_zone_road,
)
from interact.sim.sumo_map import road_map_from_net

SPECS = {
    "lane_drop": lane_drop_highway(),
    "on_ramp": on_ramp_highway(),
    "two_way": two_way_road(),
    "junction": four_way_junction(),
    "priority_junction": four_way_junction(name="priority_junction", node_type="priority", major_arms=("w", "e")),
    "work_zone": work_zone_road(),
    "grid": urban_grid(),
}


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    out = tmp_path_factory.mktemp("nets")
    return {name: (spec, build_network(spec, out)) for name, spec in SPECS.items()}


@pytest.fixture(scope="module")
def maps(built):
    return {name: road_map_from_net(path) for name, (_, path) in built.items()}


def _reachable(road, start: str) -> set[str]:
    """Lanes reachable from ``start`` along successors, through connectors only."""
    out, stack = set(), [start]
    while stack:
        for s in road.lanes[stack.pop()].successors:
            if s not in out:
                out.add(s)
                if road.lanes[s].kind == LaneKind.CONNECTOR:
                    stack.append(s)
    return out


@pytest.mark.parametrize("name", SPECS)
def test_lanes_per_edge_with_widths_and_speeds(built, maps, name):
    spec, _ = built[name]
    road = maps[name]
    driving = {k for k, lane in road.lanes.items() if lane.kind == LaneKind.DRIVING}
    assert driving == {e.lane_id(i) for e in spec.edges for i in range(e.num_lanes)}
    assert all(k.startswith(":") for k, lane in road.lanes.items() if lane.kind == LaneKind.CONNECTOR)
    for edge in spec.edges:
        for i in range(edge.num_lanes):
            lane = road.lanes[edge.lane_id(i)]
            np.testing.assert_allclose(lane.width, edge.lane_width)
            assert lane.speed_limit == pytest.approx(edge.speed)
    nodes = {n.id: np.array([n.x, n.y]) for n in spec.nodes}
    for edge in spec.edges:  # junctions cut lanes back from the nodes, by much less than half an edge here
        span = float(np.hypot(*(nodes[edge.to_node] - nodes[edge.from_node])))
        assert road.lanes[edge.lane_id(0)].length > 0.5 * span


@pytest.mark.parametrize("name", SPECS)
def test_map_validates_and_graph_is_consistent(maps, name):
    road = maps[name]
    validate_map(road)
    for lane in road.lanes.values():
        for s in lane.successors:
            assert lane.id in road.lanes[s].predecessors
            # SUMO lanes start where their predecessor ends.
            np.testing.assert_allclose(road.lanes[s].centerline[0], lane.centerline[-1], atol=0.02)
        if lane.left is not None:
            assert road.lanes[lane.left].right == lane.id
        if lane.opposite is not None:
            assert road.lanes[lane.opposite].opposite == lane.id


def test_lane_drop_ending_lane_and_through_lanes(maps):
    road = maps["lane_drop"]
    assert road.lanes["before_0"].successors == ()  # the dropped rightmost lane ends at the junction
    assert _reachable(road, "before_1") == {":drop_0_0", "after_0"}
    assert _reachable(road, "before_2") == {":drop_0_1", "after_1"}
    assert road.follow("before_1", 1e3) == ["before_1", ":drop_0_0", "after_0"]
    b = [road.lanes[f"before_{i}"] for i in range(3)]
    assert [(lane.right, lane.left) for lane in b] == [
        (None, "before_1"), ("before_0", "before_2"), ("before_1", None)
    ]
    # Lane 0 is the rightmost: heading +x, right is -y.
    assert b[0].centerline[0, 1] < b[1].centerline[0, 1] < b[2].centerline[0, 1]


def test_on_ramp_joins_an_acceleration_lane_that_ends(maps):
    road = maps["on_ramp"]
    assert _reachable(road, "ramp_0") == {":merge_0_0", "merge_lane_0"}
    assert road.lanes["merge_lane_0"].successors == ()
    assert road.lanes["merge_lane_0"].left == "merge_lane_1"
    assert road.follow("main_in_0", 1e3) == ["main_in_0", ":merge_1_0", "merge_lane_1", ":merge_end_0_0", "main_out_0"]
    assert road.follow("main_in_1", 1e3)[-1] == "main_out_1"


def test_two_way_road_lanes_are_each_others_opposite(maps):
    road = maps["two_way"]
    east, west = road.lanes["east_0"], road.lanes["west_0"]
    assert (east.opposite, west.opposite) == ("west_0", "east_0")
    assert (east.left, east.right, west.left, west.right) == (None, None, None, None)
    assert abs(float(wrap_angle(east.heading[0] - west.heading[0]))) == pytest.approx(np.pi)
    # Side by side, the opposite lane to the left (+y for eastbound) one lane width away.
    assert west.centerline[0, 1] - east.centerline[0, 1] == pytest.approx(3.5, abs=0.02)


def test_junction_connectors_chain_every_turn_but_u_turns(maps):
    road = maps["junction"]
    assert road.metadata["area_junctions"] == ["c"]
    for arm in "nesw":
        reached = {k for k in _reachable(road, f"{arm}_in_0") if road.lanes[k].kind == LaneKind.DRIVING}
        assert reached == {f"{o}_out_0" for o in "nesw" if o != arm}
    straight = road.follow("n_in_0", 200.0)  # the straightest successor at each fork
    assert straight[-1] == "s_out_0" and road.lanes[straight[1]].kind == LaneKind.CONNECTOR


@pytest.mark.parametrize("name", SPECS)
def test_drivable_area_contains_every_lane_and_junction(maps, name):
    road = maps[name]
    res = road.resolution
    for lane in road.lanes.values():
        # Raster cells are judged at their centres, so an open road end is exact to one cell only.
        start = 0.0 if lane.predecessors else res
        stop = lane.length if lane.successors else lane.length - res
        xy, _ = interpolate_polyline(lane.centerline, lane.arclength, np.linspace(start, stop, int(lane.length) + 2))
        assert road.is_drivable(xy).all(), lane.id
        assert (road.signed_distance(xy) <= 0.0).all(), lane.id
        assert (road.signed_distance(lane.centerline) <= res).all(), lane.id
    for poly in road.areas:
        lo, hi = poly.min(axis=0), poly.max(axis=0)
        grid = np.stack(np.meshgrid(np.linspace(lo[0], hi[0], 25), np.linspace(lo[1], hi[1], 25)), -1).reshape(-1, 2)
        inner = grid[points_in_polygon(grid, poly)]
        assert len(inner) > 0 and (road.signed_distance(inner) <= res).all()  # one cell at the polygon edge


def _scene(road, lane_id: str, s: float, route: tuple[str, ...], speed: float) -> Scene:
    lane = road.lanes[lane_id]
    xy, heading = interpolate_polyline(lane.centerline, lane.arclength, np.array([s]))
    ego = EgoState(float(xy[0, 0]), float(xy[0, 1]), float(wrap_angle(heading[0])), speed)
    goal = road.lanes[route[-1]].centerline[-1]
    return Scene(road, ego, Agents.empty(20), Route(route, goal)).validate()


@pytest.mark.parametrize(
    ("name", "lane", "route"),
    [
        ("lane_drop", "before_0", ("before_1", ":drop_0_0", "after_0")),  # must leave the ending lane
        ("junction", "s_in_0", ("s_in_0", ":c_8_0", ":c_14_0", "w_out_0")),  # left turn
    ],
)
def test_interact_plans_on_the_extracted_map(maps, name, lane, route):
    scene = _scene(maps[name], lane, 100.0, route, speed=10.0)
    result = InteractPlanner(InteractConfig(cem=CEMConfig(iterations=4))).plan(scene)
    assert not result.fell_back, result.error
    horizon = result.refined.shape[1]  # the optimised part; beyond it the plan is extrapolated
    assert maps[name].is_drivable(result.trajectory.poses[:horizon, :2]).all()
    assert np.hypot(*(result.trajectory.poses[-1, :2] - [scene.ego.x, scene.ego.y])) > 20.0  # it drives on


def test_closed_lane_is_drivable_area_without_neighbours_or_connections(tmp_path):
    base = lane_drop_highway(name="closed")
    before = replace(base.edges[0], disallow=((2, "all"),))
    spec = replace(base, edges=(before, base.edges[1]), connections=base.connections[:1])
    road = road_map_from_net(build_network(spec, tmp_path))
    validate_map(road)
    closed = road.lanes["before_2"]
    assert road.metadata["closed_lanes"] == ["before_2"]
    assert (closed.left, closed.right, closed.successors) == (None, None, ())
    assert road.lanes["before_1"].left is None
    assert road.is_drivable(closed.centerline).all()


def test_same_spec_same_bytes(tmp_path):
    spec = on_ramp_highway()
    a = build_network(spec, tmp_path / "a").read_bytes()
    b = build_network(spec, tmp_path / "b").read_bytes()
    assert a == b
    assert b"generated on" not in a  # the timestamped header is stripped


def test_netconvert_error_names_the_spec_field(tmp_path):
    spec = NetworkSpec(
        "broken",
        nodes=(NodeSpec("a", 0.0, 0.0), NodeSpec("b", 100.0, 0.0)),
        edges=(EdgeSpec("ab", "a", "b"), EdgeSpec("bx", "b", "nowhere")),
    )
    with pytest.raises(NetconvertError) as info:
        build_network(spec, tmp_path)
    assert info.value.field == "edges['bx'].to_node"
    assert "nowhere" in str(info.value) and "nowhere" in info.value.stderr
    assert not (tmp_path / "broken.net.xml").exists()


@pytest.mark.parametrize(
    ("extra", "field"),
    [
        (ConnectionSpec("before", "nowhere", 1, 0), "connections[2].to_edge"),  # unknown edge
        (ConnectionSpec("before", "after", 0, 5), "connections[0, 1, 2]"),  # no lane 5 on 'after'
    ],
)
def test_netconvert_connection_errors_name_the_connections(tmp_path, extra, field):
    base = lane_drop_highway(name="bad_connection")
    with pytest.raises(NetconvertError) as info:
        build_network(replace(base, connections=(*base.connections, extra)), tmp_path)
    assert info.value.field == field


def test_spec_errors_name_the_field():
    with pytest.raises(ValueError, match=r"edges\['e'\]\.num_lanes"):
        EdgeSpec("e", "a", "b", num_lanes=0)
    with pytest.raises(ValueError, match=r"edges\['e'\]\.disallow"):
        EdgeSpec("e", "a", "b", num_lanes=2, disallow=((2, "all"),))
    with pytest.raises(ValueError, match=r"nodes\['n'\]\.type"):
        NodeSpec("n", 0.0, 0.0, "roundabout")
    with pytest.raises(ValueError, match=r"nodes\['a'\]: duplicate"):
        NetworkSpec("x", nodes=(NodeSpec("a", 0, 0), NodeSpec("a", 1, 0)), edges=())


def test_opposite_found_by_topology_without_sumo_neigh(built, tmp_path):
    _, path = built["two_way"]
    stripped = tmp_path / "two_way_no_neigh.net.xml"
    stripped.write_text("".join(ln for ln in path.read_text().splitlines(True) if "<neigh" not in ln))
    road = road_map_from_net(stripped)
    assert (road.lanes["east_0"].opposite, road.lanes["west_0"].opposite) == ("west_0", "east_0")


def test_work_zone_lane_is_in_the_graph_but_closed_to_sumo_cars(built, maps):
    road = maps["work_zone"]
    assert road.follow("before_0", 1e3) == ["before_0", "zone_0", "after_0"]  # the map does not know the cones
    assert (road.lanes["zone_0"].left, road.lanes["zone_1"].right) == ("zone_1", "zone_0")
    assert road.metadata["closed_lanes"] == []
    import sumolib

    net = sumolib.net.readNet(str(built["work_zone"][1]))
    assert not net.getLane("zone_0").allows("passenger") and net.getLane("zone_1").allows("passenger")


def test_priority_junction_left_turn_yields_to_the_oncoming_main_road(built, maps):
    road = maps["priority_junction"]
    left = [k for k in _reachable(road, "w_in_0") if road.lanes[k].kind == LaneKind.DRIVING]
    assert sorted(left) == ["e_out_0", "n_out_0", "s_out_0"]
    import sumolib

    net = sumolib.net.readNet(str(built["priority_junction"][1]), withInternal=True)
    assert net.getNode("c").getType() == "priority"
    # The main road goes first: the left turn (w -> n) must yield, the oncoming straight (e -> w) need not.
    left_turn = net.getEdge("w_in").getOutgoing()[net.getEdge("n_out")]
    assert left_turn and all(c.getState() == "m" for c in left_turn)
    straight = net.getEdge("e_in").getOutgoing()[net.getEdge("w_out")][0]
    assert straight.getState() == "M"


def test_grid_has_four_traffic_light_junctions_and_connected_streets(built, maps):
    spec, path = built["grid"]
    road = maps["grid"]
    assert sorted(road.metadata["area_junctions"]) == ["j11", "j12", "j21", "j22"]
    import sumolib

    net = sumolib.net.readNet(str(path))
    assert sorted(tl.getID() for tl in net.getTrafficLights()) == ["j11", "j12", "j21", "j22"]
    assert len(spec.edges) == 24
    for edge in spec.edges:  # every street into a junction continues into the three others (no U-turn)
        if edge.to_node in ("j11", "j12", "j21", "j22"):
            reached = {k for k in _reachable(road, edge.lane_id(0)) if road.lanes[k].kind == LaneKind.DRIVING}
            assert len(reached) == 3 and edge.lane_id(0).split("_")[0] not in {r.split("_")[1] for r in reached}
