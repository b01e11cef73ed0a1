"""The nuScenes detection vocabulary shared by data, model, metric and pictures."""

from __future__ import annotations

import math

#: The 10 detection classes in the mmdet3d order; labels are indices into this tuple.
CLASSES: tuple[str, ...] = (
    "car",
    "truck",
    "trailer",
    "bus",
    "construction_vehicle",
    "bicycle",
    "motorcycle",
    "pedestrian",
    "traffic_cone",
    "barrier",
)

#: The 8 nuScenes attributes in the mmdet3d order; attribute labels index this tuple, -1 means none.
ATTRIBUTES: tuple[str, ...] = (
    "cycle.with_rider",
    "cycle.without_rider",
    "pedestrian.moving",
    "pedestrian.standing",
    "pedestrian.sitting_lying_down",
    "vehicle.moving",
    "vehicle.parked",
    "vehicle.stopped",
)

#: The attribute a class gets when the speed rule does not decide ("" = the class has none).
DEFAULT_ATTRIBUTE: dict[str, str] = {
    "car": "vehicle.parked",
    "truck": "vehicle.parked",
    "trailer": "vehicle.parked",
    "bus": "vehicle.moving",
    "construction_vehicle": "vehicle.parked",
    "bicycle": "cycle.without_rider",
    "motorcycle": "cycle.without_rider",
    "pedestrian": "pedestrian.moving",
    "traffic_cone": "",
    "barrier": "",
}

_VEHICLES = ("car", "construction_vehicle", "bus", "truck", "trailer")
_CYCLES = ("bicycle", "motorcycle")


def attribute_from_speed(name: str, vx: float, vy: float) -> str:
    """The attribute the usual nuScenes submission rule gives a predicted box (moving above 0.2 m/s)."""
    if name not in DEFAULT_ATTRIBUTE:
        raise ValueError(f"name: expected one of {CLASSES}, got {name!r}")
    speed = math.hypot(vx, vy) if math.isfinite(vx) and math.isfinite(vy) else 0.0
    if speed > 0.2:
        if name in _VEHICLES:
            return "vehicle.moving"
        if name in _CYCLES:
            return "cycle.with_rider"
        return DEFAULT_ATTRIBUTE[name]
    if name == "pedestrian":
        return "pedestrian.standing"
    if name == "bus":
        return "vehicle.stopped"
    return DEFAULT_ATTRIBUTE[name]
