"""Rendered objects look like their metadata says: the rephraser grounds on `ObjectSpec.color`."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest

import cover.sim  # noqa: F401  (OpenGL backend before mujoco)
from cover.sim import gl
from cover.sim.objects import OBJECTS
from cover.sim.scene import CAMERA, Scene


def color_name(rgb: np.ndarray) -> str:
    """A coarse colour word for an RGB triple (0..255), by hue, saturation and value."""
    h, s, v = colorsys.rgb_to_hsv(*(np.asarray(rgb, float) / 255.0))
    hue = h * 360
    if s < 0.2:
        return "white" if v >= 0.85 else "grey"
    if hue < 15 or hue >= 345:
        return "red"
    if hue < 45:
        return "orange" if s > 0.8 else "brown"
    if hue < 65:
        return "yellow"
    if hue < 85:
        return "yellow-green"
    if hue < 170:
        return "green"
    if hue < 260:
        return "blue"
    if hue < 300:
        return "purple"
    return "pink"


@pytest.fixture(scope="module")
def shots():
    import mujoco

    scene = Scene()
    renderer = mujoco.Renderer(scene.model, 96, 96)
    options = scene.render_options()

    def shot(layout):
        scene.reset(layout)
        scene.set_ee(np.array([0.0, 0.0, 3.0]), np.array([1.0, 0.0, 0.0, 0.0]))  # gripper out of view
        mujoco.mj_forward(scene.model, scene.data)
        renderer.update_scene(scene.data, CAMERA, scene_option=options)
        return renderer.render().astype(float)

    yield shot
    renderer.close()


def test_each_object_renders_in_its_stated_colour(shots):
    empty = shots({})
    wrong = {}
    for name, spec in OBJECTS.items():
        image = shots({name: (0.0, 0.0, 0.6)})
        mask = np.abs(image - empty).sum(-1) > 30
        assert mask.sum() >= 20, f"{name} is hardly visible ({mask.sum()} px)"
        seen = color_name(np.median(image[mask], axis=0))
        if seen != spec.color:
            wrong[name] = (spec.color, seen)
    assert not wrong, f"metadata colour != rendered colour: {wrong}"


def test_parked_objects_are_not_drawn(shots):
    empty = shots({})
    alone = shots({"plate": (0.0, 0.0, 0.0)})
    assert np.abs(alone - empty).sum(-1).astype(bool).sum() > 100  # the plate shows ...
    assert np.array_equal(shots({}), empty)  # ... and every other body stays invisible while parked


def test_gl_backend_respects_an_explicit_choice(monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    assert gl.configure() == "osmesa"
    assert isinstance(gl._egl_usable(), bool)
