"""Scene MJCF: the Panda on a table, the task's fixture (wiper or mug), the object, cameras.

World frame: x points away from the robot base, z up, the table top is the plane
``z = TABLE_TOP_Z`` (metres). The robot base sits on the table at the origin. Every geom gets a
semantic label id (``Scene.geom_label``), used to turn segmentation renders into label images.

Bodies: ``obj0 … obj{n-1}`` (object pieces, free), ``wiper`` (sweep-trash, free), ``mug``
(object-in-cup, free, heavy). Cameras: ``front`` (third person) and ``wrist`` (on the hand).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from aba_domain.catalog import BackgroundSpec, Catalog, ObjectSpec, Part
from aba_domain.palette import (
    DEFAULT_SPECULAR,
    FLOOR_RGB,
    MUG_RGB,
    SKY_RGB,
    WIPER_BLADE_RGB,
    WIPER_HANDLE_RGB,
)

from .robot import robot_xml

TABLE_TOP_Z = 0.0  # m
TABLE_CENTER = (0.45, 0.0)
TABLE_HALF = (0.55, 0.6)
PHYSICS_DT = 0.002  # s
FRONT_CAMERA = {"pos": (1.02, 0.0, 0.52), "target": (0.49, 0.0, 0.04), "fovy": 52.0}

# Wiper (sweep-trash): body frame at the grip point; the handle is squeezed along y.
WIPER_HANDLE_HALF = (0.012, 0.008, 0.040)  # m
WIPER_HANDLE_Z = -0.005  # handle centre below the grip point
WIPER_BLADE_HALF = (0.055, 0.004, 0.014)
WIPER_BLADE_Z = -0.059  # blade centre; blade bottom 7.3 cm below the grip point
WIPER_MASS = (0.03, 0.02)  # handle, blade (kg)

# Mug (object-in-cup): a cylinder wall of box segments on a bottom disc.
MUG_INNER_RADIUS = 0.045
MUG_WALL = 0.006
MUG_HEIGHT = 0.085  # rim height above the table
MUG_BOTTOM = 0.008  # bottom thickness
MUG_SEGMENTS = 24
MUG_MASS = 0.35


def _f(v: object) -> str:
    return " ".join(f"{x:.6g}" for x in np.ravel(np.asarray(v, dtype=float)))


def look_at_xyaxes(pos: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """MuJoCo camera ``xyaxes`` (6,) for a camera at ``pos`` looking at ``target``."""
    fwd = np.asarray(target, float) - np.asarray(pos, float)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    return np.concatenate([right, np.cross(right, fwd)])


def front_projection(image_size: int) -> np.ndarray:
    """(3, 4) pinhole projection of the front camera at ``image_size``² pixels: world point (m, as
    a homogeneous column) → (u, v, w) with pixel (u/w, v/w), origin at the top-left. MuJoCo's
    camera looks along its −z with y up, and ``fovy`` is the vertical field of view."""
    pos, target = np.asarray(FRONT_CAMERA["pos"], float), np.asarray(FRONT_CAMERA["target"], float)
    xy = look_at_xyaxes(pos, target, np.array([0.0, 0.0, 1.0]))
    x, y = xy[:3], xy[3:]
    z = np.cross(x, y)
    f = 0.5 * image_size / np.tan(np.deg2rad(float(FRONT_CAMERA["fovy"])) / 2)
    rot = np.stack([x, -y, -z])  # rows: image right, image down, forward
    k = np.array([[f, 0.0, image_size / 2], [0.0, f, image_size / 2], [0.0, 0.0, 1.0]])
    return k @ np.concatenate([rot, -(rot @ pos)[:, None]], axis=1)


# ----------------------------------------------------------------------------- meshes
def _prism_vertices(n: int, radius: float, half: float, phase: float = 0.0) -> np.ndarray:
    ang = phase + 2 * np.pi * np.arange(n) / n
    ring = np.stack([radius * np.cos(ang), radius * np.sin(ang)], axis=1)
    return np.concatenate([np.c_[ring, -half * np.ones(n)], np.c_[ring, half * np.ones(n)]])


def mesh_vertices(part: Part) -> np.ndarray | None:
    """Vertices (k, 3) of the convex mesh for mesh shapes, ``None`` for MuJoCo primitives."""
    if part.shape == "hexagon":
        return _prism_vertices(6, part.size[0], part.size[1], np.pi / 6)
    if part.shape == "octagon":  # faces (not edges) at ±x and ±y: lies on a face, grips on faces
        return _prism_vertices(8, part.size[0], part.size[1], np.pi / 8)
    if part.shape == "triangle":  # equilateral triangle of side s in the xy plane, thickness 2h
        s, h = part.size
        return _prism_vertices(3, s / np.sqrt(3), h, np.pi / 2)
    if part.shape == "cone":  # base at −half, apex at +half, along z
        r, h = part.size
        base = _prism_vertices(16, r, h)[:16]
        return np.concatenate([base, [[0.0, 0.0, h]]])
    return None


def part_half_extents(part: Part) -> np.ndarray:
    """Half extents (3,) of a part's axis-aligned box in its own frame (m)."""
    s = part.size
    return {
        "sphere": lambda: np.array([s[0]] * 3),
        "box": lambda: np.array(s),
        "ellipsoid": lambda: np.array(s),
        "cylinder": lambda: np.array([s[0], s[0], s[1]]),
        "capsule": lambda: np.array([s[0], s[0], s[1] + s[0]]),
        "hexagon": lambda: np.array([s[0], s[0], s[1]]),
        "octagon": lambda: np.array([s[0], s[0], s[1]]),
        "cone": lambda: np.array([s[0], s[0], s[1]]),
        "triangle": lambda: np.array([s[0] / np.sqrt(3), s[0] / 2, s[1]]),
    }[part.shape]()


def euler_to_matrix(euler_deg: tuple[float, float, float]) -> np.ndarray:
    """MuJoCo's default intrinsic "xyz" euler sequence (degrees) → rotation (3, 3)."""
    quat = np.zeros(4)
    mujoco.mju_euler2Quat(quat, np.radians(euler_deg), "xyz")
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def object_aabb(obj: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) corners (3,) of one piece's bounding box (colliding parts) in its body frame (m)."""
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for part in obj.parts:
        if part.role == "visual":
            continue
        half = part_half_extents(part)
        rot = euler_to_matrix(part.euler)
        ext = np.abs(rot) @ half
        lo = np.minimum(lo, np.asarray(part.pos) - ext)
        hi = np.maximum(hi, np.asarray(part.pos) + ext)
    return lo, hi


# ----------------------------------------------------------------------------- MJCF pieces
def _assets(obj: ObjectSpec, bg: BackgroundSpec) -> str:
    out = []
    tex = ""
    if bg.texture:
        tex = "texture='tabletex' texrepeat='6 6' texuniform='true'"
        out.append(f"<texture name='tabletex' type='2d' builtin='{bg.texture}' rgb1='{_f(bg.rgba[:3])}' "
                   f"rgb2='{_f(bg.rgb2)}' mark='{bg.mark}' markrgb='{_f(bg.markrgb)}' random='{bg.random:g}' "
                   "width='256' height='256'/>")
        rgba = (1.0, 1.0, 1.0, bg.rgba[3])
    else:
        rgba = bg.rgba
    out.append(f"<material name='tablemat' {tex} rgba='{_f(rgba)}' specular='0.1' shininess='0.1'/>")
    for j, part in enumerate(obj.parts):
        verts = mesh_vertices(part)
        if verts is not None:
            out.append(f"<mesh name='objmesh{j}' vertex='{_f(verts)}'/>")
        # geom rgba overrides the material's colour; the material gives the surface finish
        out.append(f"<material name='objmat{j}' specular='{part.specular:g}' shininess='{part.shininess:g}'/>")
    return "".join(out)


def _part_geom(name: str, j: int, part: Part, rgba: tuple[float, ...], obj: ObjectSpec, mass: float) -> str:
    verts = mesh_vertices(part)
    if verts is not None:
        shape = f"type='mesh' mesh='objmesh{j}'"
    else:
        size = part.size[:1] if part.shape == "sphere" else part.size
        shape = f"type='{part.shape}' size='{_f(size)}'"
    solref = f" solref='{_f(obj.solref)}'" if obj.solref else ""
    role = {"both": "", "visual": " contype='0' conaffinity='0'", "collision": " group='3'"}[part.role]
    return (f"<geom name='{name}' {shape} pos='{_f(part.pos)}' euler='{_f(np.radians(part.euler))}' "
            f"material='objmat{j}' rgba='{_f(rgba)}' "
            f"mass='{mass:.6g}' friction='{_f(obj.friction)}' condim='4'{solref}{role}/>")


def object_body_xml(obj: ObjectSpec, piece: int) -> str:
    """One free body for piece ``piece`` of ``obj`` (geoms ``obj{piece}_p{j}``)."""
    volumes = np.array([0.0 if p.role == "visual" else np.prod(part_half_extents(p)) for p in obj.parts])
    masses = obj.mass * volumes / volumes.sum()
    geoms = []
    for j, part in enumerate(obj.parts):
        rgba = part.rgba
        if obj.piece_rgba and j == 0:
            rgba = obj.piece_rgba[piece % len(obj.piece_rgba)]
        geoms.append(_part_geom(f"obj{piece}_p{j}", j, part, rgba, obj, float(masses[j])))
    return f"<body name='obj{piece}' pos='0 0 {-1 - piece:.3f}'><freejoint name='obj{piece}_free'/>{''.join(geoms)}</body>"


def wiper_xml() -> str:
    h, b = WIPER_HANDLE_HALF, WIPER_BLADE_HALF
    return (f"<body name='wiper' pos='0.5 0 0.3'><freejoint name='wiper_free'/>"
            f"<geom name='wiper_handle' type='box' size='{_f(h)}' pos='0 0 {WIPER_HANDLE_Z}' rgba='{_f((*WIPER_HANDLE_RGB, 1))}' "
            f"mass='{WIPER_MASS[0]}' friction='1.2 0.01 0.001' condim='4'/>"
            f"<geom name='wiper_neck' type='box' size='0.008 0.006 0.006' pos='0 0 {WIPER_BLADE_Z + b[2] + 0.002}' "
            f"rgba='{_f((*WIPER_HANDLE_RGB, 1))}' mass='0.002' contype='0' conaffinity='0'/>"
            f"<geom name='wiper_blade' type='box' size='{_f(b)}' pos='0 0 {WIPER_BLADE_Z}' rgba='{_f((*WIPER_BLADE_RGB, 1))}' "
            f"mass='{WIPER_MASS[1]}' friction='0.15 0.005 0.0001' condim='3'/>"
            f"<site name='blade' pos='0 0 {WIPER_BLADE_Z - b[2]}' size='0.003' group='5'/></body>")


def mug_xml() -> str:
    r_mid = MUG_INNER_RADIUS + MUG_WALL / 2
    seg_half_w = r_mid * np.tan(np.pi / MUG_SEGMENTS) + 0.0008
    wall_h = (MUG_HEIGHT - MUG_BOTTOM) / 2
    seg_mass = 0.6 * MUG_MASS / MUG_SEGMENTS
    # The bottom is a convex 24-gon prism mesh ("mugbottom" asset): MuJoCo's cylinder–cylinder
    # contact let cylindrical objects fall through a thin cylinder disc.
    geoms = [f"<geom name='mug_bottom' type='mesh' mesh='mugbottom' pos='0 0 {MUG_BOTTOM / 2}' "
             f"mass='{0.3 * MUG_MASS:.4f}' material='mugmat'/>"]
    for k in range(MUG_SEGMENTS):
        a = 2 * np.pi * k / MUG_SEGMENTS
        geoms.append(f"<geom name='mug_wall{k}' type='box' size='{MUG_WALL / 2} {seg_half_w:.5f} {wall_h:.4f}' "
                     f"pos='{r_mid * np.cos(a):.5f} {r_mid * np.sin(a):.5f} {MUG_BOTTOM + wall_h:.4f}' "
                     f"euler='0 0 {a:.5f}' mass='{seg_mass:.4f}' material='mugmat'/>")
    # Handle on the +x side, made of three boxes.
    ro = MUG_INNER_RADIUS + MUG_WALL
    for k, (pos, size) in enumerate([((ro + 0.012, 0, 0.068), (0.012, 0.006, 0.005)),
                                     ((ro + 0.012, 0, 0.022), (0.012, 0.006, 0.005)),
                                     ((ro + 0.022, 0, 0.045), (0.005, 0.006, 0.025))]):
        geoms.append(f"<geom name='mug_handle{k}' type='box' size='{_f(size)}' pos='{_f(pos)}' "
                     f"mass='{0.1 * MUG_MASS / 3:.4f}' material='mugmat'/>")
    return f"<body name='mug' pos='0.5 0.17 {TABLE_TOP_Z}'><freejoint name='mug_free'/>{''.join(geoms)}</body>"


def scene_xml(task: str, obj: ObjectSpec, bg: BackgroundSpec) -> str:
    """The whole scene as an MJCF string."""
    r = robot_xml()
    fc = FRONT_CAMERA
    xy = look_at_xyaxes(np.array(fc["pos"]), np.array(fc["target"]), np.array([0.0, 0.0, 1.0]))
    fixture = wiper_xml() if task == "sweep-trash" else mug_xml()
    pieces = "".join(object_body_xml(obj, k) for k in range(obj.pieces))
    tz = TABLE_TOP_Z
    return f"""<mujoco model="aba_{task}">
  <compiler angle="radian" meshdir="{r.meshdir}" autolimits="true"/>
  <option timestep="{PHYSICS_DT}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual><quality shadowsize="0" offsamples="0"/><global offwidth="640" offheight="640"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.4 0.4 0.4" specular="0.1 0.1 0.1"/></visual>
  <statistic center="0.5 0 0.1" extent="0.6"/>
  <asset>{r.assets}{_assets(obj, bg)}
    <mesh name="mugbottom" vertex="{_f(_prism_vertices(MUG_SEGMENTS, MUG_INNER_RADIUS + MUG_WALL, MUG_BOTTOM / 2))}"/>
    <material name="mugmat" rgba="{_f((*MUG_RGB, 1))}" specular="{DEFAULT_SPECULAR}" shininess="0.6"/>
    <material name="floormat" rgba="{_f((*FLOOR_RGB, 1))}"/>
    <texture name="sky" type="skybox" builtin="gradient" rgb1="{_f(SKY_RGB[0])}" rgb2="{_f(SKY_RGB[1])}" width="64" height="64"/></asset>
  <default>{r.defaults}</default>
  <worldbody>
    <light name="top" pos="0.5 0 1.6" dir="0 0 -1" directional="true" diffuse="0.55 0.55 0.55" specular="0.2 0.2 0.2" castshadow="false"/>
    <light name="side" pos="1.2 -0.8 1.2" dir="-0.5 0.5 -0.7" directional="true" diffuse="0.25 0.25 0.25" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 {tz - 0.76}" size="4 4 0.1" material="floormat"/>
    <geom name="table" type="box" pos="{TABLE_CENTER[0]} {TABLE_CENTER[1]} {tz - 0.02}" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.02"
          material="tablemat" friction="0.5 0.005 0.0001" condim="3"/>
    <camera name="front" pos="{_f(fc['pos'])}" xyaxes="{_f(xy)}" fovy="{fc['fovy']}"/>
    <body name="robot_base" pos="0 0 {tz}">{r.body}</body>
    {fixture}
    {pieces}
  </worldbody>
  <actuator>{r.actuators}</actuator>
</mujoco>"""


@dataclass
class Scene:
    """A compiled scene and its semantic bookkeeping."""

    task: str
    obj: ObjectSpec
    background: BackgroundSpec
    model: mujoco.MjModel
    labels: dict[int, str]  # label id → name (the catalogue's table)
    geom_label: np.ndarray  # (ngeom,) uint8 label id per geom
    piece_bodies: list[int]  # body ids of the object pieces
    fixture_body: int  # wiper or mug body id


def _robot_body_ids(model: mujoco.MjModel) -> set[int]:
    root = model.body("robot_base").id
    ids = set()
    for b in range(model.nbody):
        k = b
        while k > 0 and k != root:
            k = model.body_parentid[k]
        if k == root:
            ids.add(b)
    return ids


def build_scene(task: str, obj: ObjectSpec, bg: BackgroundSpec, catalog: Catalog) -> Scene:
    """Compile the scene for ``task`` with ``obj`` on background ``bg``."""
    model = mujoco.MjModel.from_xml_string(scene_xml(task, obj, bg))
    labels = catalog.labels()
    ids = {name: i for i, name in labels.items()}
    robot = _robot_body_ids(model)
    fixture = model.body("wiper" if task == "sweep-trash" else "mug").id
    pieces = [model.body(f"obj{k}").id for k in range(obj.pieces)]
    geom_label = np.zeros(model.ngeom, dtype=np.uint8)
    for g in range(model.ngeom):
        b = model.geom_bodyid[g]
        if b in robot:
            geom_label[g] = ids["robot"]
        elif b == fixture:
            geom_label[g] = ids["wiper" if task == "sweep-trash" else "mug"]
        elif b in pieces:
            geom_label[g] = ids[obj.label]
        elif model.geom(g).name == "table":
            geom_label[g] = ids["table"]
    return Scene(task=task, obj=obj, background=bg, model=model, labels=labels, geom_label=geom_label,
                 piece_bodies=pieces, fixture_body=fixture)
