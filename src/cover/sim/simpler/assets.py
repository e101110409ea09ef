"""ManiSkill 3's asset tree for SIMPLER's Bridge tasks, laid out from a SIMPLER checkout, with stand-ins.

ManiSkill 3 reads everything under `$MS_ASSET_DIR/data/`:

    tasks/bridge_v2_real2sim_dataset/custom/          object models (collision.obj + textured.{obj,dae,glb}) and
                                                      their info JSON (bounding boxes, scales, densities)
    tasks/bridge_v2_real2sim_dataset/real_inpainting/ the real background images (visual matching, paper §4.3)
    tasks/bridge_v2_real2sim_dataset/stages/          bridge_table_1_v1.glb (flat table), bridge_table_1_v2.glb (sink)
    robots/widowx/wx250s.urdf (+ .srdf, meshes)       the WidowX 250s description

`layout_assets(source, out)` builds that tree from a SIMPLER checkout (simpler-env/ManiSkill2_real2sim: `data/custom`,
`data/real_inpainting`, `mani_skill2_real2sim/assets/descriptions/widowx_description`) or from another ManiSkill asset
tree, by symbolic links to the source files. Where a file the tasks need is missing it writes a stand-in and records
it, with how it differs from the original, in `STAND_INS_FILE`:

- a stage glb: a flat box whose top is the table plane (world z = `TABLE_TOP_Z`). With the real background overlay
  the stage is never seen (it is green-screened away); it only carries the objects. For the sink setting the sink
  basin itself is a separate, genuine object model (`custom/models/sink`), so the same box stands in for the counter.
- an object's visual mesh: the object's collision mesh, in one flat colour (the median colour of the model's own
  texture images where there are any).
- the robot's SRDF (`wx250s.srdf`): without it each finger collides with the gripper bar it slides along and the
  fingers never move (measured: the finger joints stay at 0.037 m under a close command, and the contact forces push
  the arm off its target); the stand-in disables exactly the finger-gripper body pairs.

Files that are not stand-ins are never overwritten, so genuine assets downloaded with ManiSkill's own downloader
(`python -m mani_skill.utils.download_asset bridge_v2_real2sim widowx250s`) stay as they are; a stand-in is replaced
by a link as soon as the genuine file appears in a source. `check_assets(root, names)` raises `SimplerAssetsError`
naming every missing file and the command that lays them out.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from cover.atomic import write_bytes_atomic

log = logging.getLogger(__name__)

BRIDGE_DIR = Path("data/tasks/bridge_v2_real2sim_dataset")  # relative to the ManiSkill asset root
ROBOT_DIR = Path("data/robots/widowx")
STAND_INS_FILE = BRIDGE_DIR / "cover_stand_ins.json"
EXTRA_MODEL_JSON = "info_cover_extra_v0.json"  # bounding boxes of the non-Bridge models our OOD scenes use
STAGES = {"flat_table": "bridge_table_1_v1.glb", "sink": "bridge_table_1_v2.glb"}
TABLE_TOP_Z = 0.87  # world height of the Bridge table plane (the objects' initial z in SIMPLER minus their half height)
# ManiSkill places the stage glb (y-up) at p = -scene_offset with q = [0.707, 0.707, 0, 0] (+90° about x)
STAGE_OFFSET = np.array([2.0634, 2.8313, 0.0])
STAND_IN_TABLE = {"x": (-0.80, 0.60), "y": (-0.70, 0.70), "thickness": 0.10}  # world extent of the stand-in table (m)
VISUAL_NAMES = ("textured.obj", "textured.dae", "textured.glb")  # the order ManiSkill's Bridge envs look for
# finger-gripper pairs the SRDF must exempt from collision (SAPIEN honours only reason="Default")
FINGER_PAIRS = tuple(
    (finger, body)
    for finger in ("left_finger_link", "right_finger_link")
    for body in ("gripper_bar_link", "gripper_link", "gripper_prop_link")
)

# How to lay the tree out, quoted by every error about missing assets.
FIX = (
    "lay the assets out with `cover sim simpler-assets --from <SIMPLER checkout: ManiSkill2_real2sim> --out DIR` "
    "(or download them with `python -m mani_skill.utils.download_asset bridge_v2_real2sim widowx250s`) and pass "
    "that DIR as the asset root (SimplerConfig.assets or $MS_ASSET_DIR)"
)


class SimplerAssetsError(FileNotFoundError):
    """Assets the SIMPLER tasks need are missing; the message names each one and how to lay them out."""


@dataclass(frozen=True)
class StandIn:
    """One generated file standing in for a missing original."""

    path: str  # relative to the asset root
    kind: str  # "stage" | "visual"
    differs: str  # how it differs from the original


@dataclass
class AssetReport:
    """What `layout_assets` did."""

    root: str  # the ManiSkill asset root (pass as MS_ASSET_DIR / SimplerConfig.assets)
    linked: int = 0  # files linked from the source
    kept: int = 0  # files already present and left untouched
    stand_ins: list[StandIn] = field(default_factory=list)  # stand-ins present after this run (new or kept)
    replaced: list[str] = field(default_factory=list)  # earlier stand-ins replaced by the genuine file


@dataclass(frozen=True)
class _Source:
    """Where a source folder keeps each part of the tree (None: the part is absent)."""

    custom: Path | None
    inpainting: Path | None
    stages: tuple[Path, ...]
    robot: Path | None


def _find_source(source: Path) -> _Source:
    """Recognise a ManiSkill asset tree (its root or its `data/`) or a SIMPLER checkout."""
    if not source.is_dir():
        raise SimplerAssetsError(f"source folder {source} does not exist; {FIX}")
    for data in (source / "data", source):
        bridge = data / "tasks/bridge_v2_real2sim_dataset"
        if bridge.is_dir():
            robot = data / "robots/widowx"
            return _Source(
                custom=bridge / "custom" if (bridge / "custom").is_dir() else None,
                inpainting=bridge / "real_inpainting" if (bridge / "real_inpainting").is_dir() else None,
                stages=(bridge / "stages",),
                robot=robot if (robot / "wx250s.urdf").is_file() else None,
            )
    data = source / "data"
    if (data / "custom").is_dir() or (data / "real_inpainting").is_dir():
        robot = source / "mani_skill2_real2sim/assets/descriptions/widowx_description"
        return _Source(
            custom=data / "custom" if (data / "custom").is_dir() else None,
            inpainting=data / "real_inpainting" if (data / "real_inpainting").is_dir() else None,
            stages=(data / "custom" / "stages", data / "stages", data / "hab2_bench_assets" / "stages"),
            robot=robot if (robot / "wx250s.urdf").is_file() else None,
        )
    raise SimplerAssetsError(
        f"{source} is neither a SIMPLER checkout (data/custom, data/real_inpainting) nor a ManiSkill asset tree "
        f"(data/tasks/bridge_v2_real2sim_dataset); {FIX}"
    )


def _load_stand_ins(root: Path) -> dict[str, StandIn]:
    path = root / STAND_INS_FILE
    if not path.is_file():
        return {}
    return {d["path"]: StandIn(**d) for d in json.loads(path.read_text())}


class _Tree:
    """The output tree being laid out: links genuine files, never touches a file that is not a stand-in."""

    def __init__(self, root: Path, report: AssetReport) -> None:
        self.root = root
        self.report = report
        self.stand_ins = _load_stand_ins(root)

    def is_stand_in(self, rel: Path) -> bool:
        return str(rel) in self.stand_ins

    def link(self, src: Path, rel: Path) -> None:
        dst = self.root / rel
        if dst.is_symlink() and Path(os.readlink(dst)) == src.resolve():
            self.report.linked += 1
            return
        if dst.exists() or dst.is_symlink():
            if not self.is_stand_in(rel) and not dst.is_symlink():
                self.report.kept += 1  # a genuine (e.g. downloaded) file: leave it
                return
            if self.is_stand_in(rel):
                self.report.replaced.append(str(rel))
                del self.stand_ins[str(rel)]
            dst.unlink()
        dst.parent.mkdir(parents=True, exist_ok=True)
        os.symlink(src.resolve(), dst)
        self.report.linked += 1

    def link_tree(self, src: Path, rel: Path) -> None:
        for path in sorted(src.rglob("*")):
            if path.is_file():
                self.link(path, rel / path.relative_to(src))

    def stand_in(self, rel: Path, data: bytes, kind: str, differs: str) -> None:
        dst = self.root / rel
        if (dst.exists() or dst.is_symlink()) and not self.is_stand_in(rel):
            self.report.kept += 1
            return
        write_bytes_atomic(dst, data)
        self.stand_ins[str(rel)] = StandIn(str(rel), kind, differs)

    def save(self) -> None:
        self.report.stand_ins = sorted(self.stand_ins.values(), key=lambda s: s.path)
        data = json.dumps([asdict(s) for s in self.report.stand_ins], indent=2).encode()
        write_bytes_atomic(self.root / STAND_INS_FILE, data)


def stand_in_table_glb() -> bytes:
    """A flat box (glb, y-up, in the stage's own frame) whose top lies at world z = TABLE_TOP_Z."""
    import trimesh

    (x0, x1), (y0, y1), t = STAND_IN_TABLE["x"], STAND_IN_TABLE["y"], STAND_IN_TABLE["thickness"]
    # world (x, y, z) = R_x(+90°) · local + STAGE_OFFSET, i.e. local = (x - ox, z, oy - y)
    lo = np.array([x0 - STAGE_OFFSET[0], TABLE_TOP_Z - t, STAGE_OFFSET[1] - y1])
    hi = np.array([x1 - STAGE_OFFSET[0], TABLE_TOP_Z, STAGE_OFFSET[1] - y0])
    box = trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))
    box.visual.face_colors = [150, 130, 110, 255]
    return trimesh.Scene(box).export(file_type="glb")


def stand_in_srdf() -> bytes:
    """The WidowX SRDF: collisions off between each finger and the gripper body it slides along."""
    pairs = "".join(f'  <disable_collisions link1="{a}" link2="{b}" reason="Default"/>\n' for a, b in FINGER_PAIRS)
    return f'<?xml version="1.0" ?>\n<robot name="wx250s">\n{pairs}</robot>\n'.encode()


def _texture_colour(model_dir: Path) -> tuple[float, float, float] | None:
    """Median RGB in [0, 1] over the model's texture images (opaque, not near-black pixels), or None."""
    from PIL import Image

    pixels = []
    for path in sorted(model_dir.iterdir()):
        if path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
            continue
        im = np.asarray(Image.open(path).convert("RGBA").resize((64, 64)), dtype=np.float64) / 255.0
        px = im[..., :3][(im[..., 3] > 0.5) & (im[..., :3].max(-1) > 0.08)]
        pixels.append(px)
    if not pixels or not sum(len(p) for p in pixels):
        return None
    r, g, b = np.median(np.concatenate(pixels), axis=0)
    return float(r), float(g), float(b)


def visual_from_collision(collision_obj: Path, colour: tuple[float, float, float]) -> tuple[bytes, bytes]:
    """(textured.obj, textured.mtl) bytes: the collision mesh's vertices and faces in one flat colour."""
    lines = [line for line in collision_obj.read_text().splitlines() if line.startswith(("v ", "f "))]
    faces = [" ".join(p.split("/")[0] for p in line.split()[1:]) for line in lines if line.startswith("f ")]
    verts = [line for line in lines if line.startswith("v ")]
    obj = ["mtllib textured.mtl", "usemtl stand_in", *verts, *(f"f {f}" for f in faces)]
    mtl = ["newmtl stand_in", "Kd {:.4f} {:.4f} {:.4f}".format(*colour), "Ka 0 0 0", "Ks 0.1 0.1 0.1", "d 1"]
    return ("\n".join(obj) + "\n").encode(), ("\n".join(mtl) + "\n").encode()


def _extra_model_info(custom: Path, names: Iterable[str]) -> dict[str, dict]:
    """Bounding boxes of models the Bridge info JSON lacks, from their collision meshes (density: water-ish)."""
    import trimesh

    out = {}
    for name in names:
        mesh = trimesh.load(custom / "models" / name / "collision.obj", force="mesh")
        lo, hi = mesh.bounds
        out[name] = {"bbox": {"min": lo.round(5).tolist(), "max": hi.round(5).tolist()}, "scales": [1.0], "density": 500}
    return out


def layout_assets(source: str | Path, out: str | Path, extra_models: Iterable[str] = ()) -> AssetReport:
    """Lay ManiSkill's asset tree for SIMPLER's Bridge tasks out under `out`, linking `source` and writing stand-ins.

    `extra_models`: object models outside the Bridge info JSON (OOD distractors) whose bounding boxes are written to
    `custom/EXTRA_MODEL_JSON`. Default: those of `cover.sim.simpler.tasks`.
    """
    src = _find_source(Path(source).expanduser())
    root = Path(out).expanduser().resolve()
    report = AssetReport(root=str(root))
    tree = _Tree(root, report)
    if src.custom is not None:
        tree.link_tree(src.custom, BRIDGE_DIR / "custom")
    if src.inpainting is not None:
        tree.link_tree(src.inpainting, BRIDGE_DIR / "real_inpainting")
    if src.robot is not None:
        tree.link_tree(src.robot, ROBOT_DIR)
        if not (src.robot / "wx250s.srdf").is_file():
            tree.stand_in(
                ROBOT_DIR / "wx250s.srdf",
                stand_in_srdf(),
                "robot",
                "generated: disables collisions between each finger and the gripper bar/link/prop links "
                f"({len(FINGER_PAIRS)} pairs), without which the fingers lock; the original's pair list was not in the copy",
            )

    for setting, name in STAGES.items():
        rel = BRIDGE_DIR / "stages" / name
        genuine = next((d / name for d in src.stages if (d / name).is_file()), None)
        if genuine is not None:
            tree.link(genuine, rel)
        else:
            x, y = STAND_IN_TABLE["x"], STAND_IN_TABLE["y"]
            what = "flat table" if setting == "flat_table" else "table around the sink (the sink basin is the genuine `sink` model)"
            tree.stand_in(
                rel,
                stand_in_table_glb(),
                "stage",
                f"{what}: a {x[1] - x[0]:.2f} × {y[1] - y[0]:.2f} m box with its top at world z = {TABLE_TOP_Z} m, no "
                "walls, cabinets or scanned geometry; hidden by the real background overlay, it only carries the objects",
            )

    from cover.sim.simpler.tasks import models_needed

    models, extra = models_needed()
    extra = tuple(extra_models) or extra
    custom = root / BRIDGE_DIR / "custom"
    for model in models:
        model_dir = custom / "models" / model
        collision = model_dir / "collision.obj"
        if not collision.is_file() or any((model_dir / v).exists() and not tree.is_stand_in(_rel(root, model_dir / v)) for v in VISUAL_NAMES):
            continue
        measured = _texture_colour(model_dir)
        colour = measured or (0.5, 0.5, 0.5)
        obj, mtl = visual_from_collision(collision, colour)
        how = "median of its own texture images" if measured else "grey: no texture image in the copy"
        differs = (
            f"visual of `{model}`: its collision mesh (convex pieces, no texture) in one flat colour "
            f"rgb({colour[0]:.2f}, {colour[1]:.2f}, {colour[2]:.2f}) ({how}); the original textured.dae is a textured mesh"
        )
        tree.stand_in(_rel(root, model_dir / "textured.mtl"), mtl, "visual", differs)
        tree.stand_in(_rel(root, model_dir / "textured.obj"), obj, "visual", differs)
    present = [m for m in extra if (custom / "models" / m / "collision.obj").is_file()]
    if present:
        info = json.dumps(_extra_model_info(custom, present), indent=1).encode()
        rel = BRIDGE_DIR / "custom" / EXTRA_MODEL_JSON
        tree.stand_in(rel, info, "info", "generated: bounding boxes of the OOD scenes' extra models from their collision meshes")
    tree.save()
    return report


def _rel(root: Path, path: Path) -> Path:
    return path.relative_to(root)


def resolve_root(assets: str | Path | None = None) -> Path:
    """The asset root: `assets`, else $MS_ASSET_DIR, else ~/.maniskill (ManiSkill's own default)."""
    if assets:
        return Path(assets).expanduser().resolve()
    env = os.environ.get("MS_ASSET_DIR")
    return Path(env).expanduser().resolve() if env else Path.home() / ".maniskill"


def check_assets(root: str | Path, relpaths: Iterable[str | Path]) -> None:
    """Raise SimplerAssetsError naming every missing file of `relpaths` (relative to the asset root)."""
    root = Path(root)
    if not (root / "data").is_dir():
        raise SimplerAssetsError(f"SIMPLER asset folder {root / 'data'} does not exist; {FIX}")
    # a pattern ("textured.*") is present when anything matches it
    missing = [str(root / p) for p in map(str, relpaths) if not (any(root.glob(p)) if "*" in p else (root / p).exists())]
    if missing:
        raise SimplerAssetsError(f"SIMPLER assets missing under {root}: {', '.join(missing)}; {FIX}")
