"""SIMPLER asset layout: links, stand-ins (reported, replaced by genuine files), missing-asset errors.

Pure file operations on a hand-made miniature SIMPLER checkout; ManiSkill is never imported here.
"""

from __future__ import annotations

import json
import os

import pytest

from cover.sim.simpler import assets as sa


def _mini_checkout(root):
    """A SIMPLER checkout with one textured model, one model lacking its visual, a background and the robot."""
    custom = root / "data" / "custom"
    for model, visual in (("bridge_carrot_generated_modified", True), ("eggplant", False)):
        d = custom / "models" / model
        d.mkdir(parents=True)
        (d / "collision.obj").write_text("v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 2 3\nf 1//1 3//1 4//1\n")
        if visual:
            (d / "textured.dae").write_text("<COLLADA/>")
    (custom / "info_bridge_custom_v0.json").write_text("{}")
    (root / "data" / "real_inpainting").mkdir(parents=True)
    (root / "data" / "real_inpainting" / "bridge_real_eval_1.png").write_bytes(b"png")
    robot = root / "mani_skill2_real2sim" / "assets" / "descriptions" / "widowx_description"
    (robot / "meshes_wx250s").mkdir(parents=True)
    (robot / "wx250s.urdf").write_text("<robot/>")
    (robot / "meshes_wx250s" / "base.obj").write_text("v 0 0 0\n")
    return root


def test_layout_links_sources_and_reports_each_stand_in(tmp_path):
    src = _mini_checkout(tmp_path / "simpler")
    out = tmp_path / "assets"
    report = sa.layout_assets(src, out, extra_models=("bridge_carrot_generated_modified",))
    bridge = out / sa.BRIDGE_DIR
    carrot = bridge / "custom/models/bridge_carrot_generated_modified/textured.dae"
    assert carrot.is_symlink() and os.readlink(carrot) == str((src / "data/custom/models/bridge_carrot_generated_modified/textured.dae").resolve())
    assert (out / sa.ROBOT_DIR / "meshes_wx250s" / "base.obj").is_symlink()
    stand_ins = {s.path: s for s in report.stand_ins}
    # the two stages, the eggplant's visual (obj + mtl), the SRDF and the extra-model info are generated
    expected = {
        str(sa.BRIDGE_DIR / "stages/bridge_table_1_v1.glb"),
        str(sa.BRIDGE_DIR / "stages/bridge_table_1_v2.glb"),
        str(sa.BRIDGE_DIR / "custom/models/eggplant/textured.obj"),
        str(sa.BRIDGE_DIR / "custom/models/eggplant/textured.mtl"),
        str(sa.ROBOT_DIR / "wx250s.srdf"),
        str(sa.BRIDGE_DIR / "custom" / sa.EXTRA_MODEL_JSON),
    }
    assert set(stand_ins) == expected
    assert all(s.differs for s in report.stand_ins)
    # the visual stand-in is the collision mesh: same vertices, faces without normal indices
    obj = (bridge / "custom/models/eggplant/textured.obj").read_text().splitlines()
    assert [line for line in obj if line.startswith("v ")] == ["v 0 0 0", "v 0.1 0 0", "v 0 0.1 0", "v 0 0 0.1"]
    assert [line for line in obj if line.startswith("f ")] == ["f 1 2 3", "f 1 3 4"]
    # the SRDF exempts each finger from the gripper links it slides along, with the reason SAPIEN honours
    srdf = (out / sa.ROBOT_DIR / "wx250s.srdf").read_text()
    assert srdf.count('reason="Default"') == 6 and 'link1="left_finger_link" link2="gripper_bar_link"' in srdf
    # the extra-model info is the collision mesh's bounding box
    info = json.loads((bridge / "custom" / sa.EXTRA_MODEL_JSON).read_text())
    assert info["bridge_carrot_generated_modified"]["bbox"] == {"min": [0.0, 0.0, 0.0], "max": [0.1, 0.1, 0.1]}
    recorded = json.loads((out / sa.STAND_INS_FILE).read_text())
    assert {d["path"] for d in recorded} == expected


def test_stand_in_table_top_lies_on_the_table_plane_after_the_stage_pose():
    import numpy as np
    import trimesh

    mesh = trimesh.load(trimesh.util.wrap_as_stream(sa.stand_in_table_glb()), file_type="glb", force="mesh")
    # ManiSkill's stage pose: +90° about x (y-up glb), then the offset
    rot = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
    world = trimesh.transformations.transform_points(mesh.vertices, rot) + sa.STAGE_OFFSET
    assert world[:, 2].max() == pytest.approx(sa.TABLE_TOP_Z, abs=1e-6)
    # it spans the robot's workspace (SIMPLER's objects lie around x = -0.16, y = 0)
    assert world[:, 0].min() < -0.5 < 0.4 < world[:, 0].max()
    assert world[:, 1].min() < -0.5 < 0.5 < world[:, 1].max()


def test_genuine_files_are_kept_and_replace_stand_ins(tmp_path):
    src = _mini_checkout(tmp_path / "simpler")
    out = tmp_path / "assets"
    genuine_stage = out / sa.BRIDGE_DIR / "stages/bridge_table_1_v1.glb"
    genuine_stage.parent.mkdir(parents=True)
    genuine_stage.write_bytes(b"downloaded")  # e.g. from ManiSkill's own downloader
    report = sa.layout_assets(src, out)
    assert genuine_stage.read_bytes() == b"downloaded"
    assert str(sa.BRIDGE_DIR / "stages/bridge_table_1_v1.glb") not in {s.path for s in report.stand_ins}
    # the eggplant's visual appears in the source: the stand-in gives way to a link on the next layout
    (src / "data/custom/models/eggplant/textured.dae").write_text("<COLLADA/>")
    (src / "data/custom/models/eggplant/textured.obj").write_text("v 1 1 1\n")
    again = sa.layout_assets(src, out)
    rel = str(sa.BRIDGE_DIR / "custom/models/eggplant/textured.obj")
    assert rel in again.replaced and rel not in {s.path for s in again.stand_ins}
    assert (out / rel).is_symlink()


def test_missing_asset_folder_and_files_are_named(tmp_path):
    with pytest.raises(sa.SimplerAssetsError, match="does not exist"):
        sa.layout_assets(tmp_path / "nowhere", tmp_path / "out")
    with pytest.raises(sa.SimplerAssetsError, match=str(tmp_path / "empty")):
        (tmp_path / "empty").mkdir()
        sa.layout_assets(tmp_path / "empty", tmp_path / "out")
    missing_root = tmp_path / "no_assets"
    with pytest.raises(sa.SimplerAssetsError, match=str(missing_root / "data")):
        sa.check_assets(missing_root, ["data/robots/widowx/wx250s.urdf"])
    (missing_root / "data").mkdir(parents=True)
    with pytest.raises(sa.SimplerAssetsError, match="wx250s.urdf.*simpler-assets"):
        sa.check_assets(missing_root, ["data/robots/widowx/wx250s.urdf"])


def test_env_names_the_missing_asset_root_before_building(tmp_path):
    from cover.sim.simpler.env import SimplerEnv

    with pytest.raises(sa.SimplerAssetsError, match=str(tmp_path / "absent" / "data")):
        SimplerEnv("simpler/carrot_on_plate", assets=str(tmp_path / "absent"))
