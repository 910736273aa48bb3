"""SUMO traffic lights -> the scene's ``SignalState``s (docs/scene-format.md, "signals").

Every link of a SUMO traffic light (one connection from an incoming to an outgoing lane) runs through its own
internal *via* lane, which ``interact.sim.sumo_map`` keeps under its SUMO id as a junction connector. So the
signal of a link is the signal of that connector: per (incoming, outgoing) lane pair, as nuPlan keys traffic
lights by lane connector. Its stop line is the end of the incoming lane (where SUMO's drivers stop and the
connector starts), across the incoming lane's final direction.

SUMO facts relied on (libsumo 1.28):

* ``trafficlight.getControlledLinks(tls)`` lists per link index the ``(incoming, outgoing, via)`` lane ids of
  that link; it is fixed for a run (the networks' programs never change their links), so it is read once.
* ``trafficlight.getRedYellowGreenState(tls)`` has one character per link index: ``r``/``R`` red, ``u``
  red-amber (green follows; vehicles must not go yet), ``y``/``Y`` amber, ``G`` priority green, ``g`` green
  that yields to foes, ``s`` stop then go (a right-turn arrow), ``o``/``O`` off (blinking / no signal).
* Links of pedestrian crossings run from and through pedestrian lanes, which the road map leaves out; a net
  built without internal links has no via lanes. Neither gives a map connector to key a signal by, so such
  links are skipped.
"""

from __future__ import annotations

from interact.core.roadmap import RoadMap
from interact.core.types import SignalState

SUMO_LINK_STATES = {
    "r": "red", "R": "red", "u": "red",
    "y": "amber", "Y": "amber",
    "G": "green", "g": "green",
    "s": "unknown", "o": "unknown", "O": "unknown",
}
"""SUMO link-state character -> ``SignalState.state``. ``s`` (stop, then go when clear) is no signal a planner
waits for, so it is unknown, as are the switched-off states."""


class SignalReader:
    """Reads the signal of every controlled connector of ``road`` from a running SUMO (``traci``: the libsumo
    module) once per step: ``read()`` -> ``Scene.signals``.

    The links, their lanes and stop lines are looked up once; a step costs one ``getRedYellowGreenState`` per
    traffic light, and new ``SignalState``s only when some light changed (lights switch every few seconds).
    """

    def __init__(self, traci, road: RoadMap):
        self._tls = traci.trafficlight
        # Per traffic light: (link index, connector lane id, stop xy [m], stop heading [rad]).
        self._links: dict[str, list[tuple[int, str, tuple[float, float], float]]] = {}
        for tls in self._tls.getIDList():
            links = []
            for index, connections in enumerate(self._tls.getControlledLinks(tls)):
                for incoming, _outgoing, via in connections:
                    if via in road.lanes and incoming in road.lanes:
                        lane = road.lanes[incoming]
                        xy = (float(lane.centerline[-1, 0]), float(lane.centerline[-1, 1]))
                        links.append((index, via, xy, float(lane.heading[-1])))
            self._links[tls] = links
        self._states: tuple[str, ...] | None = None
        self._signals: tuple[SignalState, ...] = ()

    def read(self) -> tuple[SignalState, ...]:
        """The signals at the current SUMO step, one per controlled connector (in traffic-light, link order)."""
        states = tuple(self._tls.getRedYellowGreenState(tls) for tls in self._links)
        if states != self._states:
            self._states = states
            self._signals = tuple(
                SignalState(lane_id, SUMO_LINK_STATES.get(chars[index], "unknown"), xy, heading)
                for chars, links in zip(states, self._links.values(), strict=True)
                for index, lane_id, xy, heading in links
            )
        return self._signals
