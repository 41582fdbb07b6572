"""The LED layout a vehicle carries for the overhead camera (``[camera.leds]`` of its model file).

The thesis tracked the USV and the robots by two infrared LEDs on the centre
line, near the bow and near the stern (Sections 2.1 and 3.4, Appendix A).  The
layout is declared in the vehicle's model file::

    [camera.leds]
    bow    = { x = 0.17,  y = 0.0, z = 0.05, radius = 0.015 }   # body frame, m
    stern  = { x = -0.17, y = 0.0, z = 0.05, radius = 0.008 }
    marker = { x = 0.17,  y = 0.06, z = 0.05, radius = 0.008 }  # optional third LED
    tolerance = 0.008      # m, allowed error of the measured LED spacing
    max_speed = 0.8        # m/s, bound used to gate frame-to-frame jumps
    max_yaw_rate = 2.0     # rad/s, same for the heading

``x`` forward, ``y`` to port, ``z`` up from the floor or water plane, all in the
body frame whose origin is the model's pose ``(x, y, psi)``.  The pose is the
midpoint and heading of the bow and stern LEDs, moved to the body origin.

Bow and stern must be told apart in a single image: either by size (the
radius ratio is at least :data:`MIN_SIZE_RATIO`) or by a marker LED whose
image under the half-turn that swaps bow and stern lands at least
:data:`MIN_FLIP_SEPARATION` tolerances away from where it is.  A layout with
neither is refused with a :class:`ModelError` naming the file and key.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import ModelError
from .load import check_keys, read_toml, resolve_model_path

LED_KEYS = {"x", "y", "z", "radius", "description"}
LAYOUT_KEYS = {"description", "bow", "stern", "marker", "tolerance", "max_speed", "max_yaw_rate"}
CAMERA_KEYS = {"leds", "description"}

#: smallest radius ratio (larger / smaller) that tells bow and stern apart by size
MIN_SIZE_RATIO = 1.4
#: a marker must move by at least this many tolerances under the bow-stern swap
MIN_FLIP_SEPARATION = 4.0
#: any other distance between LEDs must differ from the bow-stern spacing by this many tolerances
MIN_SPACING_MARGIN = 3.0


@dataclass(frozen=True)
class Led:
    """One LED in the body frame (m)."""

    x: float
    y: float
    z: float
    radius: float


@dataclass(frozen=True)
class LedLayout:
    model: str
    file: Path
    bow: Led
    stern: Led
    marker: Led | None
    tolerance: float
    max_speed: float
    max_yaw_rate: float
    by_size: bool          # bow and stern differ in size
    by_marker: bool        # a marker tells them apart

    @property
    def spacing(self) -> float:
        """Bow-stern distance in the plane (m)."""
        return math.hypot(self.bow.x - self.stern.x, self.bow.y - self.stern.y)

    @property
    def axis_angle(self) -> float:
        """Angle of the stern-to-bow vector in the body frame (rad); 0 on the centre line."""
        return math.atan2(self.bow.y - self.stern.y, self.bow.x - self.stern.x)

    @property
    def midpoint(self) -> tuple[float, float]:
        return ((self.bow.x + self.stern.x) / 2, (self.bow.y + self.stern.y) / 2)

    @property
    def leds(self) -> dict[str, Led]:
        out = {"bow": self.bow, "stern": self.stern}
        if self.marker is not None:
            out["marker"] = self.marker
        return out

    @property
    def heights(self) -> tuple[float, ...]:
        return tuple(sorted({led.z for led in self.leds.values()}))

    @property
    def footprint(self) -> float:
        """Radius around the LED midpoint that holds every LED of the layout (m)."""
        mx, my = self.midpoint
        return max(math.hypot(led.x - mx, led.y - my) + led.radius for led in self.leds.values())

    def world_leds(self, pose) -> dict[str, tuple[float, float, float, float]]:
        """Each LED's plane position, height and radius at the body pose ``(x, y, psi)``."""
        x, y, psi = pose
        c, s = math.cos(psi), math.sin(psi)
        return {n: (x + c * led.x - s * led.y, y + s * led.x + c * led.y, led.z, led.radius)
                for n, led in self.leds.items()}

    def pose_from(self, bow_xy, stern_xy) -> tuple[float, float, float]:
        """Body pose from the plane positions of the bow and stern LEDs (midpoint and heading)."""
        dx, dy = bow_xy[0] - stern_xy[0], bow_xy[1] - stern_xy[1]
        psi = math.atan2(dy, dx) - self.axis_angle
        psi = (psi + math.pi) % (2 * math.pi) - math.pi
        cx, cy = (bow_xy[0] + stern_xy[0]) / 2, (bow_xy[1] + stern_xy[1]) / 2
        mx, my = self.midpoint
        c, s = math.cos(psi), math.sin(psi)
        return (cx - (c * mx - s * my), cy - (s * mx + c * my), psi)


def _num(value, file, key, positive=False, nonnegative=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ModelError(file, key, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ModelError(file, key, f"must be > 0, got {value!r}")
    if nonnegative and value < 0:
        raise ModelError(file, key, f"must be >= 0, got {value!r}")
    return float(value)


def _led(spec, file, key) -> Led:
    if spec is None:
        raise ModelError(file, key, "missing: { x, y, z, radius } in m")
    check_keys(spec, LED_KEYS, file, key)
    for k in ("x", "y", "radius"):
        if k not in spec:
            raise ModelError(file, f"{key}.{k}", "missing")
    return Led(_num(spec["x"], file, f"{key}.x"), _num(spec["y"], file, f"{key}.y"),
               _num(spec.get("z", 0.0), file, f"{key}.z", nonnegative=True),
               _num(spec["radius"], file, f"{key}.radius", positive=True))


def parse_layout(data: dict, file: Path, model: str) -> LedLayout:
    """Validate the ``[camera.leds]`` table of an already-read model file."""
    cam = data.get("camera")
    if cam is None:
        raise ModelError(file, "camera.leds", "missing: the model declares no LED layout for the camera")
    check_keys(cam, CAMERA_KEYS, file, "camera")
    table = cam.get("leds")
    key = "camera.leds"
    if table is None:
        raise ModelError(file, key, "missing: the model declares no LED layout for the camera")
    check_keys(table, LAYOUT_KEYS, file, key)
    bow = _led(table.get("bow"), file, f"{key}.bow")
    stern = _led(table.get("stern"), file, f"{key}.stern")
    marker = _led(table["marker"], file, f"{key}.marker") if "marker" in table else None
    tol = _num(table.get("tolerance", 0.008), file, f"{key}.tolerance", positive=True)
    vmax = _num(table.get("max_speed", 1.0), file, f"{key}.max_speed", positive=True)
    wmax = _num(table.get("max_yaw_rate", 3.0), file, f"{key}.max_yaw_rate", positive=True)
    spacing = math.hypot(bow.x - stern.x, bow.y - stern.y)
    if spacing < MIN_SPACING_MARGIN * tol + bow.radius + stern.radius:
        raise ModelError(file, key, f"bow and stern are {spacing:.4g} m apart: they must be separated by more "
                                    f"than their radii plus {MIN_SPACING_MARGIN:g} x tolerance ({tol:g} m)")
    ratio = max(bow.radius, stern.radius) / min(bow.radius, stern.radius)
    by_size = ratio >= MIN_SIZE_RATIO
    by_marker = False
    if marker is not None:
        mx, my = (bow.x + stern.x) / 2, (bow.y + stern.y) / 2
        moved = 2 * math.hypot(marker.x - mx, marker.y - my)     # the half-turn about the midpoint
        for name, led in (("bow", bow), ("stern", stern)):
            d = math.hypot(marker.x - led.x, marker.y - led.y)
            if d < marker.radius + led.radius + MIN_SPACING_MARGIN * tol:
                raise ModelError(file, f"{key}.marker", f"is {d:.4g} m from the {name} LED: too close to be "
                                                        "seen as a separate light")
            if abs(d - spacing) < MIN_SPACING_MARGIN * tol:
                raise ModelError(file, f"{key}.marker",
                                 f"its distance to the {name} LED ({d:.4g} m) is within {MIN_SPACING_MARGIN:g} "
                                 f"tolerances of the bow-stern spacing ({spacing:.4g} m): it would pair as bow "
                                 "and stern")
        by_marker = moved >= MIN_FLIP_SEPARATION * tol
        if not by_marker and not by_size:
            raise ModelError(file, f"{key}.marker", f"moves only {moved:.4g} m when bow and stern swap (at least "
                                                    f"{MIN_FLIP_SEPARATION * tol:.4g} m needed): it cannot tell "
                                                    "bow from stern; move it off the midpoint")
    if not (by_size or by_marker):
        raise ModelError(file, key,
                         f"bow and stern cannot be told apart: radii {bow.radius:g} m and {stern.radius:g} m "
                         f"(ratio {ratio:.3g} < {MIN_SIZE_RATIO:g}) and no marker LED; make one LED larger or "
                         "add a marker off the centre line")
    return LedLayout(model, file, bow, stern, marker, tol, vmax, wmax, by_size, by_marker)


def load_leds(name_or_path: str | Path) -> LedLayout:
    """The LED layout of a vehicle model (``usv``, ``diffdrive`` or a path to a model file)."""
    path = resolve_model_path(name_or_path, argument="--vehicle")
    data = read_toml(path)
    model = data.get("model", {}).get("name", path.stem) if isinstance(data.get("model"), dict) else path.stem
    return parse_layout(data, path, str(model))
