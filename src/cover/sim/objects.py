"""The object catalogue of the tabletop suite: semantic names, colours, shapes and the primitives drawn.

Every object and receptacle of the SIMPLER Bridge tasks (paper appendix "Bridge V2 Task Descriptions") plus
extra training objects is built from MuJoCo primitives. `ObjectSpec` carries both the geometry the scene
compiles and the metadata (noun, category, colour, shape, attributes) that the offline rephraser reads to
ground its rephrases, like a VLM seeing a "blue can" where the instruction says "redbull can"; the
metadata therefore describes what is actually rendered.

Conventions: lengths in metres; every body's origin is the centre of its footprint on the table, so a
resting object's body z equals the table height (0). Long objects lie along their body x axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

GeomType = Literal["box", "sphere", "capsule", "cylinder", "ellipsoid"]
Kind = Literal["object", "receptacle"]
Relation = Literal["on", "in", "stack"]
RGBA = tuple[float, float, float, float]


@dataclass(frozen=True)
class Part:
    """One MuJoCo geom of an object, in the object's body frame."""

    geom: GeomType  # MuJoCo geom type
    size: tuple[float, ...]  # MuJoCo `size` for that type (half extents / radius, half length)
    rgba: RGBA = (0.5, 0.5, 0.5, 1.0)  # colour; ignored when `material` is set
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)  # centre in the body frame
    euler: tuple[float, float, float] = (0.0, 0.0, 0.0)  # orientation in the body frame, degrees (xyz)
    material: str | None = None  # a textured material defined by the scene (e.g. "towel_blue")


@dataclass(frozen=True)
class ObjectSpec:
    """A graspable object or a receptacle: rendered geometry plus truthful semantic metadata."""

    name: str  # identifier, e.g. "redbull_can"
    noun: str  # how a person names it, e.g. "Red Bull can"
    phrase: str  # the words Bridge-style template instructions use, e.g. "redbull can"
    category: str  # e.g. "drink can", "vegetable", "ball", "block", "fruit", "utensil", "container"
    color: str  # dominant rendered colour, e.g. "blue"
    shape: str  # e.g. "cylinder", "capsule", "sphere", "cube", "open box"
    attributes: tuple[str, ...]  # further visual/semantic facts, e.g. ("energy drink", "metal")
    kind: Kind  # "object" (free body, graspable) or "receptacle" (static, receives objects)
    parts: tuple[Part, ...]  # the primitives drawn and collided
    radius: float  # xy bounding radius around the body origin; keeps layouts free of overlap
    height: float  # resting height above the table
    mass: float = 0.05  # kg (objects only; receptacles are static)
    grasp_height: float = 0.0  # objects: height of the grasp point above the body origin
    yaw_symmetry: float = 0.0  # objects: grasp yaw period in rad (pi: long, pi/2: square, 0: round)
    relation: Relation | None = None  # what it receives: "on" (flat), "in" (container), "stack" (block)
    support_height: float = 0.0  # receivers: height of the surface a placed object rests on
    rim_height: float = 0.0  # receivers: top of the walls ("in"), or the surface itself
    region: tuple[float, float] = (0.0, 0.0)  # receivers: half extents (x, y) of the accepted area
    round_region: bool = False  # receivers: the accepted area is a disc of radius region[0]
    template: str = ""  # receivers: Bridge-style instruction with an "{object}" slot

    @property
    def is_receiver(self) -> bool:
        return self.relation is not None


# Colours, shared so that the same word always means the same rendered colour.
ORANGE: RGBA = (1.0, 0.45, 0.05, 1.0)
FRUIT_ORANGE: RGBA = (1.0, 0.58, 0.0, 1.0)
PURPLE: RGBA = (0.36, 0.12, 0.45, 1.0)
LEAF_GREEN: RGBA = (0.2, 0.6, 0.15, 1.0)
DARK_GREEN: RGBA = (0.12, 0.38, 0.1, 1.0)
GREEN: RGBA = (0.1, 0.65, 0.2, 1.0)
YELLOW: RGBA = (0.95, 0.85, 0.1, 1.0)
RED: RGBA = (0.82, 0.08, 0.08, 1.0)
BLUE: RGBA = (0.12, 0.3, 0.85, 1.0)
NAVY_BLUE: RGBA = (0.1, 0.18, 0.62, 1.0)
SILVER: RGBA = (0.78, 0.78, 0.8, 1.0)
WHITE: RGBA = (0.97, 0.97, 0.97, 1.0)
CERAMIC: RGBA = (0.93, 0.93, 0.9, 1.0)
TENNIS: RGBA = (0.8, 0.95, 0.2, 1.0)
BROWN: RGBA = (0.45, 0.28, 0.12, 1.0)
WOOD: RGBA = (0.7, 0.5, 0.3, 1.0)
PINK: RGBA = (0.95, 0.5, 0.7, 1.0)
GREY_METAL: RGBA = (0.5, 0.52, 0.55, 1.0)
TAN: RGBA = (0.8, 0.7, 0.45, 1.0)


def _shade(rgba: RGBA, factor: float) -> RGBA:
    return (rgba[0] * factor, rgba[1] * factor, rgba[2] * factor, rgba[3])


def _lying_capsule(radius: float, half_length: float, rgba: RGBA, x: float = 0.0) -> Part:
    return Part("capsule", (radius, half_length), rgba, pos=(x, 0.0, radius), euler=(0.0, 90.0, 0.0))


def _can(radius: float, half_height: float, rgba: RGBA) -> tuple[Part, ...]:
    return (
        Part("cylinder", (radius, half_height), rgba, pos=(0.0, 0.0, half_height)),
        Part("cylinder", (radius * 0.85, 0.002), SILVER, pos=(0.0, 0.0, 2 * half_height + 0.002)),
    )


def _block(rgba: RGBA, color: str) -> ObjectSpec:
    h = 0.02
    return ObjectSpec(
        name=f"{color}_block",
        noun=f"{color} block",
        phrase=f"{color} block",
        category="block",
        color=color,
        shape="cube",
        attributes=("toy", "wooden", "cube"),
        kind="object",
        parts=(Part("box", (h, h, h), rgba, pos=(0.0, 0.0, h)),),
        radius=h * math.sqrt(2.0),
        height=2 * h,
        mass=0.03,
        grasp_height=h,
        yaw_symmetry=math.pi / 2,
        relation="stack",
        support_height=2 * h,
        rim_height=2 * h,
        region=(h, h),
        template=f"stack the {{object}} on the {color} block",
    )


def _flat_disc(name: str, noun: str, color: str, rgba: RGBA, template: str, attributes: tuple[str, ...]) -> ObjectSpec:
    r, t = 0.08, 0.006
    return ObjectSpec(
        name=name,
        noun=noun,
        phrase=noun,
        category="dish",
        color=color,
        shape="flat disc",
        attributes=attributes,
        kind="receptacle",
        # a raised rim ring drawn as a slightly larger, thinner disc gives the plate its edge when seen from above
        parts=(
            Part("cylinder", (r, t), rgba, pos=(0.0, 0.0, t)),
            Part("cylinder", (r * 0.8, 0.0005), _shade(rgba, 0.92), pos=(0.0, 0.0, 2 * t)),
        ),
        radius=r,
        height=2 * t,
        relation="on",
        support_height=2 * t,
        rim_height=2 * t,
        region=(r * 0.9, r * 0.9),
        round_region=True,
        template=template,
    )


def _cloth(name: str, noun: str, color: str, material: str, template: str, attributes: tuple[str, ...]) -> ObjectSpec:
    hx, hy, t = 0.085, 0.07, 0.002
    return ObjectSpec(
        name=name,
        noun=noun,
        phrase=noun,
        category="cloth",
        color=color,
        shape="flat rectangle",
        attributes=attributes,
        kind="receptacle",
        parts=(Part("box", (hx, hy, t), pos=(0.0, 0.0, t), material=material),),
        radius=math.hypot(hx, hy),
        height=2 * t,
        relation="on",
        support_height=2 * t,
        rim_height=2 * t,
        region=(hx, hy),
        template=template,
    )


def _box_container(
    name: str, noun: str, color: str, rgba: RGBA, half: float, wall: float, template: str, attributes: tuple[str, ...]
) -> ObjectSpec:
    t = 0.003  # wall and floor half thickness
    floor = Part("box", (half, half, t), rgba, pos=(0.0, 0.0, t))
    zc = 2 * t + wall / 2
    walls = (
        Part("box", (half, t, wall / 2), rgba, pos=(0.0, half - t, zc)),
        Part("box", (half, t, wall / 2), rgba, pos=(0.0, -half + t, zc)),
        Part("box", (t, half, wall / 2), rgba, pos=(half - t, 0.0, zc)),
        Part("box", (t, half, wall / 2), rgba, pos=(-half + t, 0.0, zc)),
    )
    inner = half - 2 * t
    return ObjectSpec(
        name=name,
        noun=noun,
        phrase=noun,
        category="container",
        color=color,
        shape="open box",
        attributes=attributes,
        kind="receptacle",
        parts=(floor, *walls),
        radius=half * math.sqrt(2.0),
        height=2 * t + wall,
        relation="in",
        support_height=2 * t,
        rim_height=2 * t + wall,
        region=(inner, inner),
        template=template,
    )


def _round_container(
    name: str,
    noun: str,
    category: str,
    color: str,
    rgba: RGBA,
    radius: float,
    wall: float,
    template: str,
    attributes: tuple[str, ...],
    handles: bool = False,
    segments: int = 12,
) -> ObjectSpec:
    t = 0.003
    parts = [Part("cylinder", (radius, t), rgba, pos=(0.0, 0.0, t))]
    seg_half = radius * math.tan(math.pi / segments) + t  # segments just overlap to close the ring
    for i in range(segments):
        a = 2 * math.pi * i / segments
        parts.append(
            Part(
                "box",
                (t, seg_half, wall / 2),
                rgba,
                pos=(radius * math.cos(a), radius * math.sin(a), 2 * t + wall / 2),
                euler=(0.0, 0.0, math.degrees(a)),
            )
        )
    if handles:
        for side in (-1.0, 1.0):
            parts.append(Part("box", (0.015, 0.012, 0.004), rgba, pos=(side * (radius + 0.012), 0.0, 2 * t + wall - 0.006)))
    return ObjectSpec(
        name=name,
        noun=noun,
        phrase=noun,
        category=category,
        color=color,
        shape="open cylinder",
        attributes=attributes,
        kind="receptacle",
        parts=tuple(parts),
        radius=radius + (0.03 if handles else 0.005),
        height=2 * t + wall,
        relation="in",
        support_height=2 * t,
        rim_height=2 * t + wall,
        region=(radius - 2 * t, radius - 2 * t),
        round_region=True,
        template=template,
    )


def _object(
    name: str,
    noun: str,
    category: str,
    color: str,
    shape: str,
    attributes: tuple[str, ...],
    parts: tuple[Part, ...],
    radius: float,
    height: float,
    grasp_height: float,
    yaw_symmetry: float = 0.0,
    mass: float = 0.05,
    phrase: str | None = None,
) -> ObjectSpec:
    return ObjectSpec(
        name=name,
        noun=noun,
        phrase=phrase if phrase is not None else noun.lower(),
        category=category,
        color=color,
        shape=shape,
        attributes=attributes,
        kind="object",
        parts=parts,
        radius=radius,
        height=height,
        mass=mass,
        grasp_height=grasp_height,
        yaw_symmetry=yaw_symmetry,
    )


def _sphere(name: str, noun: str, category: str, color: str, rgba: RGBA, r: float, attributes: tuple[str, ...], mass: float) -> ObjectSpec:
    return _object(name, noun, category, color, "sphere", attributes, (Part("sphere", (r,), rgba, pos=(0.0, 0.0, r)),), r, 2 * r, r, mass=mass)


def _catalogue() -> dict[str, ObjectSpec]:
    pi = math.pi
    specs = [
        # --- the SIMPLER Bridge task objects (paper appendix, Bridge V2 task descriptions) ---
        _object(
            "carrot", "carrot", "vegetable", "orange", "capsule", ("long", "root vegetable", "green leafy top"),
            (_lying_capsule(0.015, 0.045, ORANGE), Part("cylinder", (0.009, 0.008), LEAF_GREEN, pos=(0.066, 0.0, 0.015), euler=(0.0, 90.0, 0.0))),
            radius=0.076, height=0.03, grasp_height=0.015, yaw_symmetry=pi,
        ),
        _object(
            "eggplant", "eggplant", "vegetable", "purple", "ellipsoid", ("aubergine", "glossy", "green stem"),
            (Part("ellipsoid", (0.05, 0.027, 0.027), PURPLE, pos=(0.0, 0.0, 0.027)),
             Part("cylinder", (0.011, 0.008), LEAF_GREEN, pos=(0.054, 0.0, 0.027), euler=(0.0, 90.0, 0.0))),
            radius=0.064, height=0.054, grasp_height=0.027, yaw_symmetry=pi,
        ),
        _object(
            "spoon", "spoon", "utensil", "green", "long handle with an oval bowl", ("green handle", "metal bowl", "cutlery"),
            (Part("capsule", (0.007, 0.045), GREEN, pos=(-0.02, 0.0, 0.007), euler=(0.0, 90.0, 0.0)),
             Part("ellipsoid", (0.026, 0.018, 0.006), SILVER, pos=(0.048, 0.0, 0.006))),
            radius=0.075, height=0.014, grasp_height=0.007, yaw_symmetry=pi,
        ),
        _block(GREEN, "green"),
        _block(YELLOW, "yellow"),
        _object(
            "redbull_can", "Red Bull can", "drink can", "blue", "cylinder", ("energy drink", "metal", "slim can", "silver lid"),
            _can(0.027, 0.065, NAVY_BLUE), radius=0.027, height=0.134, grasp_height=0.065, phrase="redbull can",
        ),
        _object(
            "coke_can", "Coke can", "drink can", "red", "cylinder", ("soda", "cola", "metal", "silver lid"),
            _can(0.033, 0.06, RED), radius=0.033, height=0.124, grasp_height=0.06, phrase="coke can",
        ),
        _object(
            "zucchini", "zucchini", "vegetable", "green", "capsule", ("long", "squash", "dark green"),
            (_lying_capsule(0.02, 0.06, DARK_GREEN), Part("cylinder", (0.008, 0.006), TAN, pos=(0.084, 0.0, 0.02), euler=(0.0, 90.0, 0.0))),
            radius=0.09, height=0.04, grasp_height=0.02, yaw_symmetry=pi,
        ),
        _sphere("tennis_ball", "tennis ball", "ball", "yellow-green", TENNIS, 0.032, ("fuzzy", "sports equipment"), mass=0.058),
        _sphere("pingpong_ball", "ping-pong ball", "ball", "white", WHITE, 0.02, ("light", "sports equipment", "plastic"), mass=0.01),
        _sphere("orange", "orange", "fruit", "orange", FRUIT_ORANGE, 0.036, ("citrus", "round"), mass=0.12),
        # --- extra training objects for diversity ---
        _block(RED, "red"),
        _block(BLUE, "blue"),
        _object(
            "pepper", "bell pepper", "vegetable", "red", "rounded lump", ("capsicum", "green stem"),
            (Part("ellipsoid", (0.034, 0.034, 0.03), RED, pos=(0.0, 0.0, 0.03)),
             Part("cylinder", (0.006, 0.008), LEAF_GREEN, pos=(0.0, 0.0, 0.066))),
            radius=0.035, height=0.074, grasp_height=0.03, phrase="pepper",
        ),
        _object(
            "corn", "corn", "vegetable", "yellow", "capsule", ("corn cob", "long", "kernels"),
            (_lying_capsule(0.02, 0.05, YELLOW), Part("cylinder", (0.012, 0.01), LEAF_GREEN, pos=(-0.078, 0.0, 0.02), euler=(0.0, 90.0, 0.0))),
            radius=0.09, height=0.04, grasp_height=0.02, yaw_symmetry=pi,
        ),
        _object(
            "banana", "banana", "fruit", "yellow", "curved capsule", ("long", "curved", "brown tips"),
            (Part("capsule", (0.015, 0.03), YELLOW, pos=(0.0, 0.0, 0.015), euler=(0.0, 90.0, 0.0)),
             Part("capsule", (0.014, 0.025), YELLOW, pos=(0.05, 0.012, 0.015), euler=(0.0, 90.0, 25.0)),
             Part("capsule", (0.014, 0.025), YELLOW, pos=(-0.05, 0.012, 0.015), euler=(0.0, 90.0, -25.0)),
             Part("sphere", (0.008,), BROWN, pos=(0.083, 0.026, 0.015))),
            radius=0.09, height=0.03, grasp_height=0.015, yaw_symmetry=pi,
        ),
        _object(
            "strawberry", "strawberry", "fruit", "red", "small ellipsoid", ("berry", "green leafy top", "small"),
            # slightly oblate: a prolate ellipsoid standing on its tip is unstable and tips over by itself
            (Part("ellipsoid", (0.022, 0.022, 0.02), RED, pos=(0.0, 0.0, 0.02)),
             Part("cylinder", (0.014, 0.003), LEAF_GREEN, pos=(0.0, 0.0, 0.041))),
            radius=0.022, height=0.044, grasp_height=0.02,
        ),
        _object(
            "apple", "apple", "fruit", "red", "sphere", ("round", "brown stem"),
            (Part("sphere", (0.034,), (0.75, 0.1, 0.12, 1.0), pos=(0.0, 0.0, 0.034)),
             Part("cylinder", (0.003, 0.008), BROWN, pos=(0.0, 0.0, 0.072))),
            radius=0.034, height=0.08, grasp_height=0.034, mass=0.1,
        ),
        _object(
            "lemon", "lemon", "fruit", "yellow", "ellipsoid", ("citrus", "oval"),
            (Part("ellipsoid", (0.038, 0.027, 0.027), YELLOW, pos=(0.0, 0.0, 0.027)),),
            radius=0.038, height=0.054, grasp_height=0.027, yaw_symmetry=pi,
        ),
        _object(
            "cup", "cup", "kitchenware", "pink", "cylinder", ("plastic", "drinking cup"),
            (Part("cylinder", (0.032, 0.04), PINK, pos=(0.0, 0.0, 0.04)),
             Part("cylinder", (0.026, 0.001), (0.8, 0.35, 0.55, 1.0), pos=(0.0, 0.0, 0.081))),
            radius=0.032, height=0.082, grasp_height=0.04,
        ),
        _object(
            "sponge", "sponge", "cleaning", "green", "flat box", ("green scrub top", "yellow base", "soft", "rectangular"),
            (Part("box", (0.04, 0.027, 0.011), YELLOW, pos=(0.0, 0.0, 0.011)),
             Part("box", (0.04, 0.027, 0.004), GREEN, pos=(0.0, 0.0, 0.026))),
            radius=0.049, height=0.03, grasp_height=0.015, yaw_symmetry=pi,
        ),
        _object(
            "potato", "potato", "vegetable", "brown", "ellipsoid", ("root vegetable", "lumpy"),
            (Part("ellipsoid", (0.04, 0.03, 0.025), (0.62, 0.45, 0.25, 1.0), pos=(0.0, 0.0, 0.025)),),
            radius=0.04, height=0.05, grasp_height=0.025, yaw_symmetry=pi,
        ),
        # --- receptacles ---
        _flat_disc("plate", "plate", "white", CERAMIC, "put {object} on plate", ("ceramic", "round", "dish")),
        _flat_disc("green_plate", "green plate", "green", (0.35, 0.7, 0.35, 1.0), "put {object} on the green plate", ("round", "dish")),
        _flat_disc("red_plate", "red plate", "red", (0.85, 0.3, 0.3, 1.0), "put {object} on the red plate", ("round", "dish")),
        _cloth("towel", "towel", "blue", "towel_blue", "put the {object} on the towel", ("patterned", "checkered", "cloth", "fabric")),
        _cloth("red_towel", "red towel", "red", "towel_red", "put the {object} on the red towel", ("patterned", "checkered", "cloth", "fabric")),
        ObjectSpec(
            name="cutting_board", noun="cutting board", phrase="cutting board", category="board", color="brown",
            shape="flat rectangle", attributes=("wooden", "kitchen board"), kind="receptacle",
            parts=(Part("box", (0.09, 0.065, 0.006), WOOD, pos=(0.0, 0.0, 0.006)),),
            radius=math.hypot(0.09, 0.065), height=0.012, relation="on", support_height=0.012, rim_height=0.012,
            region=(0.085, 0.06), template="put {object} on the cutting board",
        ),
        _box_container(
            "yellow_basket", "yellow basket", "yellow", YELLOW, 0.075, 0.045, "put {object} into yellow basket",
            ("plastic", "open box", "dish rack", "bin"),
        ),
        _round_container(
            "bowl", "blue bowl", "container", "blue", BLUE, 0.068, 0.035, "put {object} in the blue bowl", ("round", "open top"),
        ),
        _round_container(
            "pot", "pot", "cookware", "grey", GREY_METAL, 0.072, 0.05, "put {object} in the pot", ("metal", "cooking pot", "two handles"),
            handles=True, segments=14,
        ),
    ]
    out = {s.name: s for s in specs}
    if len(out) != len(specs):
        raise RuntimeError("duplicate object names in the catalogue")
    return out


OBJECTS: dict[str, ObjectSpec] = _catalogue()
MOVABLE: tuple[str, ...] = tuple(n for n, s in OBJECTS.items() if s.kind == "object")  # free bodies, graspable
RECEPTACLES: tuple[str, ...] = tuple(n for n, s in OBJECTS.items() if s.kind == "receptacle")  # static bodies


def get_object(name: str) -> ObjectSpec:
    """The spec named `name`, with an error listing the known names."""
    try:
        return OBJECTS[name]
    except KeyError:
        raise KeyError(f"unknown object {name!r}; known objects: {', '.join(sorted(OBJECTS))}") from None
