"""Bring-your-own models: a robot's URDF, SDF, MJCF or DART .skel file, loaded as it comes.

A robot's description is read with dartpy's parsers after three things that real files need:

* **missing meshes**: a mesh the file names but that is not on disk (a description shipped without its
  ``meshes/`` folder, a ``package://`` path outside a ROS workspace) makes DART's parsers give up on
  the whole file. Its ``<visual>`` or ``<collision>`` (MJCF: its ``<geom>``) is dropped instead, with a
  warning naming the mesh; what remains (masses, inertias, joints, limits) is the model.
* **a floating base** (a FreeJoint root: the URDF's ``floating`` joint to a ``world`` link, an SDF
  model) with ``root: fixed``: the root body is welded to the world where it stands, its children and
  everything below them moved onto the weld (their joints, limits and inertias unchanged).
* **facing**: the pipeline's characters face +X with their left on +Y (the retargeted paths and the
  left arm's mirror of the right arm's map are in that frame). A two-armed model is turned about the
  vertical so that the line from its right shoulder to its left is +Y (``face_forward``); its base
  pose is otherwise what ``base_position`` and ``base_rpy_deg`` say.
"""

from __future__ import annotations

import math
import os
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlparse

import dartpy as dart
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.errors import ConfigError
from pipeline.sim.builder import ArmDef, Built, Shape, iso
from pipeline.sim.spec import CharacterSpec, ModelArmSpec

MODEL_FORMATS = (".urdf", ".sdf", ".world", ".xml", ".skel")
"""The model files dartpy reads: URDF, SDF (a model or a world), MJCF (``.xml``) and DART's ``.skel``."""

DRAWN_KINDS = ("capsule", "cylinder", "sphere", "box", "ellipsoid")
"""The primitive shapes the videos draw; a body with none of them gets :func:`joint_capsules`."""

CAPSULE_RADIUS_M = 0.025
"""Radius of the capsules drawn between a shapeless body's joints."""

_CAPSULE_RGBA = (0.6, 0.65, 0.72, 1.0)

FACING_TOLERANCE_DEG = 0.5
"""A two-armed model whose shoulder line is turned less than this from +Y is left as it is."""


def load_model(spec: CharacterSpec) -> Built:
    """Load ``spec.model`` with dartpy's parsers and describe its arms (names; the facade checks them).

    ``Built.warnings`` lists what was dropped or changed on the way (missing meshes, a welded root,
    the turn that makes the model face +X)."""
    assert spec.model is not None
    path = Path(spec.model)
    where = str(path)
    ext = path.suffix.lower()
    if ext not in MODEL_FORMATS:
        raise ConfigError(where, f"unsupported model format {ext!r}; expected .urdf, .sdf, .xml (MJCF) or .skel")
    if not path.is_file():
        raise ConfigError(where, "no such model file")
    warnings: list[str] = []
    with tempfile.TemporaryDirectory(prefix="dsmc-model-") as tmp:
        source, packages = _without_missing_meshes(path, ext, Path(tmp), warnings)
        skels = _parse(source, ext, spec, packages, where)
    if not skels:
        raise ConfigError(where, "the model file holds no skeleton (DART could not parse it; see its log)")
    if spec.skeleton is not None:
        named = [s for s in skels if s.getName() == spec.skeleton]
        if not named:
            raise ConfigError(where, f"skeleton: no skeleton {spec.skeleton!r}; the file has {', '.join(s.getName() for s in skels)}")
        skel = named[0]
    else:
        movable = [s for s in skels if s.getNumDofs() > 0]
        skel = movable[0] if movable else skels[0]
    root = skel.getRootJoint()
    rtype = root.getType()
    if rtype == "FreeJoint" and spec.root == "fixed":
        skel = _weld_root(skel)
        warnings.append(f"{path.name}: its floating base {skel.getRootBodyNode().getName()!r} is welded to the world (root: fixed)")
        root = skel.getRootJoint()
        rtype = root.getType()
    # Roll, pitch, yaw about the fixed X, Y, Z axes (extrinsic "xyz"): R = Rz(yaw) Ry(pitch) Rx(roll).
    R_base = Rotation.from_euler("xyz", spec.base_rpy_deg, degrees=True).as_matrix()
    turn = _facing_turn(skel, spec, R_base) if spec.face_forward else 0.0
    if abs(math.degrees(turn)) > FACING_TOLERANCE_DEG:
        warnings.append(f"{path.name}: turned {math.degrees(turn):+.1f} deg about the vertical to face +X (its left on +Y)")
        R_base = Rotation.from_euler("z", turn).as_matrix() @ R_base
    base = iso(R_base, spec.base_position)
    if rtype == "FreeJoint":
        hold = spec.root_hold
        root.setTransformFromParentBodyNode(base.multiply(root.getTransformFromParentBodyNode()))
        for i in range(6):
            k, c = (hold.angular_stiffness, hold.angular_damping) if i < 3 else (hold.linear_stiffness, hold.linear_damping)
            root.setSpringStiffness(i, k)
            root.setRestPosition(i, float(root.getPosition(i)))
            root.setDampingCoefficient(i, c)
    elif rtype == "WeldJoint":
        if spec.root == "free":
            raise ConfigError(where, "root: free, but the model's root is welded to the world; set root: fixed")
        root.setTransformFromParentBodyNode(base.multiply(root.getTransformFromParentBodyNode()))
    else:
        raise ConfigError(where, f"the model's root joint is a {rtype}; only a fixed (weld) or free root is supported")
    arms: dict[str, ArmDef] = {}
    for side, a in spec.arms.items():
        arms[side] = ArmDef(
            joints=list(a.joints),
            shoulder_body=a.shoulder,
            end_body=a.end_effector,
            end_offset=np.asarray(a.end_offset, float),
        )
    return Built(skeleton=skel, arms=arms, finger_dofs=[], root_joint=root.getName(), warnings=warnings)


def model_arm_tables(skel: Any, a: ModelArmSpec, dofs: list[int], key: str, where: str) -> tuple[np.ndarray, ...]:
    """A model arm's ``(lower, upper, neutral, torque_limits)``, each ``(n,)`` (rad, N·m) over its ``dofs``: the
    file's tables where it gives them, else the model's own limits (unlimited DoFs get one turn, unlimited
    efforts inf), the neutral 0 clipped into the limits."""
    n = len(dofs)
    if a.limits_deg is not None:
        if len(a.limits_deg) != n or any(len(x) != 2 or not x[0] < x[1] for x in a.limits_deg):
            raise ConfigError(where, f"{key}.limits_deg: expected {n} pairs [lower, upper] (deg), got {a.limits_deg}")
        lim = np.radians(np.array(a.limits_deg, float))
        lower, upper = lim[:, 0], lim[:, 1]
    else:
        lower = np.array([skel.getDof(d).getPositionLowerLimit() for d in dofs])
        upper = np.array([skel.getDof(d).getPositionUpperLimit() for d in dofs])
        # A controller needs a finite box to sample and clamp in; unlimited DoFs get one turn.
        lower = np.where(np.isfinite(lower), lower, -math.pi)
        upper = np.where(np.isfinite(upper), upper, math.pi)
    if a.neutral_deg is not None:
        if len(a.neutral_deg) != n:
            raise ConfigError(where, f"{key}.neutral_deg: expected {n} angles (deg), got {list(a.neutral_deg)}")
        neutral = np.radians(np.array(a.neutral_deg, float))
        if np.any(neutral < lower) or np.any(neutral > upper):
            raise ConfigError(where, f"{key}.neutral_deg: outside the limits")
    else:
        neutral = np.clip(0.0, lower, upper)
    if a.torque_limits is None:
        torque = np.array([skel.getDof(d).getForceUpperLimit() for d in dofs])
        torque = np.where(np.isfinite(torque) & (torque > 0), torque, np.inf)
    elif isinstance(a.torque_limits, float):
        torque = np.full(n, a.torque_limits)
    else:
        if len(a.torque_limits) != n:
            raise ConfigError(where, f"{key}.torque_limits: expected {n} values (N·m), got {list(a.torque_limits)}")
        torque = np.array(a.torque_limits, float)
    if np.any(torque <= 0):
        raise ConfigError(where, f"{key}.torque_limits: must be > 0")
    return lower, upper, neutral, torque


def _parse(source: Path, ext: str, spec: CharacterSpec, packages: dict[str, Path], where: str) -> list[Any]:
    uri = str(source.resolve())
    try:
        if ext == ".urdf":
            loader = dart.utils.DartLoader()
            for name, folder in packages.items():
                loader.addPackageDirectory(name, str(folder))
            opts = dart.utils.DartLoaderOptions()
            opts.mDefaultRootJointType = (
                dart.utils.DartLoaderRootJointType.FLOATING if spec.root == "free" else dart.utils.DartLoaderRootJointType.FIXED
            )
            loader.setOptions(opts)
            skel = loader.parseSkeleton(uri)
            return [skel] if skel is not None else []
        if ext in (".sdf", ".world"):
            # A file with a <world> reads as a world; one with a bare <model> only as a skeleton.
            skels = _world_skeletons(dart.utils.SdfParser.readWorld(uri))
            if not skels:
                skel = dart.utils.SdfParser.readSkeleton(uri)
                skels = [skel] if skel is not None else []
            return skels
        if ext == ".xml":
            return _world_skeletons(dart.utils.MjcfParser.readWorld(uri))
        return _world_skeletons(dart.utils.SkelParser.readWorld(uri))
    except Exception as exc:  # dartpy raises plain RuntimeErrors for parse failures
        raise ConfigError(where, f"cannot load model ({exc})") from None


def _world_skeletons(world: Any) -> list[Any]:
    if world is None:
        return []
    skels = [world.getSkeleton(i) for i in range(world.getNumSkeletons())]
    for s in skels:
        world.removeSkeleton(s)
    return skels


# ---------------------------------------------------------------------------------------------
# Meshes
# ---------------------------------------------------------------------------------------------


def _package_dir(name: str, near: Path) -> Path | None:
    """A ROS package's folder for ``package://name/...``: a folder ``name`` at or above the model's folder
    (a description package's ``urdf/`` sits inside it), or in ``ROS_PACKAGE_PATH``."""
    for folder in (near, *near.parents):
        if folder.name == name:
            return folder
        if (folder / name).is_dir():
            return folder / name
    for root in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep):
        if root and (Path(root) / name).is_dir():
            return Path(root) / name
    return None


def _resolve_mesh(ref: str, base: Path, packages: dict[str, Path]) -> Path | None:
    """The file a mesh reference names (relative to ``base``, ``file://``, ``package://``), None if unknown."""
    url = urlparse(ref)
    if url.scheme == "package":
        folder = packages.get(url.netloc) or _package_dir(url.netloc, base)
        if folder is None:
            return None
        packages[url.netloc] = folder
        return folder / unquote(url.path).lstrip("/")
    if url.scheme == "file":
        return Path(unquote(url.path))
    if url.scheme and len(url.scheme) > 1:  # http:// and the like: nothing to look up here
        return None
    p = Path(ref)
    return p if p.is_absolute() else base / p


def _without_missing_meshes(path: Path, ext: str, tmp: Path, warnings: list[str]) -> tuple[Path, dict[str, Path]]:
    """``path``, or a copy in ``tmp`` without the shapes whose mesh files are missing (the kept meshes'
    references made absolute, so the copy reads them where they are); the ROS packages found on the way."""
    packages: dict[str, Path] = {}
    if ext == ".skel":
        return path, packages
    try:
        tree = ET.parse(path)
    except ET.ParseError as exc:
        raise ConfigError(str(path), f"cannot load model (not well-formed XML: {exc})") from None
    base = path.resolve().parent
    dropped: list[str] = []
    root = tree.getroot()
    if ext == ".xml":
        changed = _mjcf_meshes(root, base, dropped)
    else:
        changed = False
        key = "filename" if ext == ".urdf" else None
        for parent in root.iter():
            for shape in list(parent):
                if shape.tag not in ("visual", "collision"):
                    continue
                for mesh in shape.iter("mesh"):
                    ref = mesh.get("filename") if key else (mesh.findtext("uri") or "")
                    ref = (ref or "").strip()
                    found = _resolve_mesh(ref, base, packages) if ref else None
                    if found is None or not found.is_file():
                        parent.remove(shape)
                        dropped.append(ref)
                        changed = True
                        break
                    if key:
                        mesh.set(key, str(found))
                    else:
                        mesh.find("uri").text = str(found)  # type: ignore[union-attr]
                    changed = True
    if dropped:
        names = sorted(set(dropped))
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        warnings.append(f"{path.name}: {len(dropped)} shape(s) dropped, their mesh files missing ({shown})")
    if not changed:
        return path, packages
    out = tmp / path.name
    tree.write(out, encoding="utf-8", xml_declaration=True)
    return out, packages


def _mjcf_meshes(root: Any, base: Path, dropped: list[str]) -> bool:
    """MJCF: drop the ``<asset><mesh>`` whose files are missing and the ``<geom>`` that use them; the
    kept ones' files made absolute (the compiler's ``meshdir`` applied)."""
    compiler = root.find("compiler")
    meshdir = base / (compiler.get("meshdir", "") if compiler is not None else "")
    missing, changed = set(), False
    for asset in root.iter("asset"):
        for mesh in list(asset.findall("mesh")):
            ref = mesh.get("file", "")
            found = Path(ref) if Path(ref).is_absolute() else meshdir / ref
            name = mesh.get("name") or Path(ref).stem
            if not found.is_file():
                asset.remove(mesh)
                missing.add(name)
                dropped.append(ref)
            else:
                mesh.set("file", str(found))
            changed = True
    if compiler is not None and "meshdir" in compiler.attrib:
        del compiler.attrib["meshdir"]
        changed = True
    for parent in root.iter():
        for geom in list(parent.findall("geom")):
            if geom.get("mesh") in missing:
                parent.remove(geom)
    return changed


# ---------------------------------------------------------------------------------------------
# The root and the facing
# ---------------------------------------------------------------------------------------------


def _weld_root(skel: Any) -> Any:
    """A skeleton like ``skel`` whose root body (a FreeJoint's child) is welded to the world where it stands
    at the zero posture: a copy of the root body (mass, inertia, shapes) on a WeldJoint, with every
    child subtree moved onto it (DART keeps their joints, limits, inertias and shapes)."""
    old = skel.getRootBodyNode()
    new = dart.dynamics.Skeleton(skel.getName())
    joint, body = new.createWeldJointAndBodyNodePair()
    joint.setName(skel.getRootJoint().getName())
    joint.setTransformFromParentBodyNode(old.getWorldTransform())
    body.setName(old.getName())
    body.setInertia(old.getInertia())
    for k in range(old.getNumShapeNodes()):
        node = old.getShapeNode(k)
        copy = body.createShapeNode(node.getShape(), node.getName())
        copy.setRelativeTransform(node.getRelativeTransform())
        if node.hasVisualAspect():
            copy.createVisualAspect().setRGBA(node.getVisualAspect().getRGBA())
        if node.hasCollisionAspect():
            copy.createCollisionAspect()
    for child in [old.getChildBodyNode(i) for i in range(old.getNumChildBodyNodes())]:
        child.moveTo(new, body)
    return new


def _facing_turn(skel: Any, spec: CharacterSpec, R_base: np.ndarray) -> float:
    """rad about +Z that turns a two-armed model (its base rotated by ``R_base``) so that its right
    shoulder's first joint centre -> the left's is +Y; 0 for a model with one arm or unknown joints."""
    if not {"left", "right"} <= set(spec.arms):
        return 0.0
    pts = {}
    for side in ("left", "right"):
        joints = spec.arms[side].joints
        j = skel.getJoint(joints[0]) if joints else None
        if j is None:
            return 0.0  # the facade names the missing joint
        child = j.getChildBodyNode()
        T = child.getWorldTransform().matrix() @ j.getTransformFromChildBodyNode().matrix()
        pts[side] = R_base @ T[:3, 3]
    y = pts["left"] - pts["right"]
    if math.hypot(y[0], y[1]) < 1e-6:
        return 0.0
    turn = math.pi / 2 - math.atan2(y[1], y[0])
    return (turn + math.pi) % (2.0 * math.pi) - math.pi


def joint_capsules(bodies: list[Any], drawn: set[str]) -> list[Shape]:
    """Capsules for drawing (plain :class:`Shape` data, no collision) on each body not in ``drawn`` (the names of
    those with a primitive shape): from its parent joint's centre to each child joint's centre, in its frame,
    where they lie more than a centimetre apart (a robot without meshes, or whose meshes are missing, is drawn
    as its skeleton)."""
    out: list[Shape] = []
    for bn in bodies:
        if bn.getName() in drawn:
            continue
        start = np.asarray(bn.getParentJoint().getTransformFromChildBodyNode().translation(), float)
        for i in range(bn.getNumChildJoints()):
            end = np.asarray(bn.getChildJoint(i).getTransformFromParentBodyNode().translation(), float)
            d = end - start
            length = float(np.linalg.norm(d))
            if length < 0.01:
                continue
            z = d / length
            ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
            x = np.cross(ref, z)
            x /= np.linalg.norm(x)
            T = np.eye(4)
            T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
            T[:3, 3] = 0.5 * (start + end)
            out.append(Shape(bn.getName(), "capsule", (CAPSULE_RADIUS_M, length), T, _CAPSULE_RGBA))
    return out
