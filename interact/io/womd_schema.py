"""The Waymo Open Motion Dataset ``Scenario`` message, as a protobuf schema built at run time (no TensorFlow, no
protoc, no generated modules). Needs the extra ``[womd]`` (the ``protobuf`` package).

Written from Waymo's public proto definitions, ``waymo_open_dataset/protos/scenario.proto`` and ``map.proto``
(Apache-2.0): the same field numbers and wire types, package ``waymo.open_dataset``. Left out on purpose, so that
the parser skips them as unknown fields: the per-step lidar and camera tokens (``Scenario`` fields 12 and 13, absent
from most releases) and the ``Map`` wrapper message. Enums are declared as ``int32`` (the same varint on the wire),
so that a state or type added to a later release reads as its number instead of failing; ``interact.io.womd`` names
the numbers it knows.
"""

from __future__ import annotations

from functools import lru_cache

PACKAGE = "waymo.open_dataset"

_MESSAGES: dict[str, list[tuple[str, int, str, str]]] = {
    # message: [(field, number, label, type)]; type is a scalar name or a message of this schema
    "MapPoint": [("x", 1, "optional", "double"), ("y", 2, "optional", "double"), ("z", 3, "optional", "double")],
    "BoundarySegment": [("lane_start_index", 1, "optional", "int32"), ("lane_end_index", 2, "optional", "int32"),
                        ("boundary_feature_id", 3, "optional", "int64"), ("boundary_type", 4, "optional", "int32")],
    "LaneNeighbor": [("feature_id", 1, "optional", "int64"), ("self_start_index", 2, "optional", "int32"),
                     ("self_end_index", 3, "optional", "int32"), ("neighbor_start_index", 4, "optional", "int32"),
                     ("neighbor_end_index", 5, "optional", "int32"), ("boundaries", 6, "repeated", "BoundarySegment")],
    "LaneCenter": [("speed_limit_mph", 1, "optional", "double"), ("type", 2, "optional", "int32"),
                   ("interpolating", 3, "optional", "bool"), ("polyline", 8, "repeated", "MapPoint"),
                   ("entry_lanes", 9, "repeated", "int64"), ("exit_lanes", 10, "repeated", "int64"),
                   ("left_neighbors", 11, "repeated", "LaneNeighbor"),
                   ("right_neighbors", 12, "repeated", "LaneNeighbor"),
                   ("left_boundaries", 13, "repeated", "BoundarySegment"),
                   ("right_boundaries", 14, "repeated", "BoundarySegment")],
    "RoadEdge": [("type", 1, "optional", "int32"), ("polyline", 2, "repeated", "MapPoint")],
    "RoadLine": [("type", 1, "optional", "int32"), ("polyline", 2, "repeated", "MapPoint")],
    "StopSign": [("lane", 1, "repeated", "int64"), ("position", 2, "optional", "MapPoint")],
    "Crosswalk": [("polygon", 1, "repeated", "MapPoint")],
    "SpeedBump": [("polygon", 1, "repeated", "MapPoint")],
    "Driveway": [("polygon", 1, "repeated", "MapPoint")],
    "MapFeature": [("id", 1, "optional", "int64"), ("lane", 3, "optional", "LaneCenter"),
                   ("road_line", 4, "optional", "RoadLine"), ("road_edge", 5, "optional", "RoadEdge"),
                   ("stop_sign", 7, "optional", "StopSign"), ("crosswalk", 8, "optional", "Crosswalk"),
                   ("speed_bump", 9, "optional", "SpeedBump"), ("driveway", 10, "optional", "Driveway")],
    "TrafficSignalLaneState": [("lane", 1, "optional", "int64"), ("state", 2, "optional", "int32"),
                               ("stop_point", 3, "optional", "MapPoint")],
    "ObjectState": [("center_x", 2, "optional", "double"), ("center_y", 3, "optional", "double"),
                    ("center_z", 4, "optional", "double"), ("length", 5, "optional", "float"),
                    ("width", 6, "optional", "float"), ("height", 7, "optional", "float"),
                    ("heading", 8, "optional", "float"), ("velocity_x", 9, "optional", "float"),
                    ("velocity_y", 10, "optional", "float"), ("valid", 11, "optional", "bool")],
    "Track": [("id", 1, "optional", "int32"), ("object_type", 2, "optional", "int32"),
              ("states", 3, "repeated", "ObjectState")],
    "DynamicMapState": [("lane_states", 1, "repeated", "TrafficSignalLaneState")],
    "RequiredPrediction": [("track_index", 1, "optional", "int32"), ("difficulty", 2, "optional", "int32")],
    "Scenario": [("timestamps_seconds", 1, "repeated", "double"), ("tracks", 2, "repeated", "Track"),
                 ("objects_of_interest", 4, "repeated", "int32"), ("scenario_id", 5, "optional", "string"),
                 ("sdc_track_index", 6, "optional", "int32"),
                 ("dynamic_map_states", 7, "repeated", "DynamicMapState"),
                 ("map_features", 8, "repeated", "MapFeature"), ("current_time_index", 10, "optional", "int32"),
                 ("tracks_to_predict", 11, "repeated", "RequiredPrediction")],
}
"""The schema: every message and field ``interact.io.womd`` reads, numbered as in Waymo's protos."""

_ONEOF = {"MapFeature": ("feature_data", ("lane", "road_line", "road_edge", "stop_sign", "crosswalk", "speed_bump",
                                          "driveway"))}
"""``MapFeature``'s ``oneof feature_data``: one kind of feature per map feature."""

_PACKED = {("LaneCenter", "entry_lanes"), ("LaneCenter", "exit_lanes")}
"""Fields declared ``[packed = true]`` in map.proto (the parser reads packed and unpacked alike; this is for the
writer in the tests)."""


@lru_cache(maxsize=1)
def scenario_class():
    """The ``Scenario`` message class (built once): ``scenario_class().FromString(payload)`` decodes one record."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    scalar = {"double": "TYPE_DOUBLE", "float": "TYPE_FLOAT", "int32": "TYPE_INT32", "int64": "TYPE_INT64",
              "bool": "TYPE_BOOL", "string": "TYPE_STRING", "bytes": "TYPE_BYTES"}
    fdp = descriptor_pb2.FieldDescriptorProto
    file = descriptor_pb2.FileDescriptorProto(name="interact_womd_scenario.proto", package=PACKAGE, syntax="proto2")
    for name, fields in _MESSAGES.items():
        message = file.message_type.add(name=name)
        oneof = _ONEOF.get(name)
        if oneof is not None:
            message.oneof_decl.add(name=oneof[0])
        for field_name, number, label, kind in fields:
            field = message.field.add(name=field_name, number=number,
                                      label=fdp.LABEL_REPEATED if label == "repeated" else fdp.LABEL_OPTIONAL)
            if kind in scalar:
                field.type = getattr(fdp, scalar[kind])
            else:
                field.type, field.type_name = fdp.TYPE_MESSAGE, f".{PACKAGE}.{kind}"
            if (name, field_name) in _PACKED:
                field.options.packed = True
            if oneof is not None and field_name in oneof[1]:
                field.oneof_index = 0
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file)
    descriptor = pool.FindMessageTypeByName(f"{PACKAGE}.Scenario")
    if hasattr(message_factory, "GetMessageClass"):  # protobuf >= 4.21
        return message_factory.GetMessageClass(descriptor)
    return message_factory.MessageFactory(pool).GetPrototype(descriptor)
