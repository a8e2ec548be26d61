"""The per-capture video: the simulated character beside the captured figure, drawn from ``track.npz``.

Everything is drawn from the stored arrays (no DART, no simulation), so ``dsmc report`` can draw it
again later. It draws with ``cv2``, which only :mod:`pipeline.viz.encode` (converting the frames to
yuv420p and encoding them) imports besides.

A frame (``settings.width`` x ``settings.height``, BGR) holds:

* a title bar: the capture's name, the method drawn (and the one whose path is drawn beside it), and
  the capture time ``t``;
* on the left (60%), the simulated character of ``settings.method``: every recorded shape at its
  body's pose (capsules and spheres shaded by a Lambert light across their width, boxes as shaded
  faces, far to near) above a 1 m / 0.25 m ground grid at z = 0, and over it, within t +- 1.5 s, the
  captured end-point path per arm (grey, the future lighter) and the targets (red, the past paler);
  the last 1.5 s of the simulated end point (fading; every other method's thinner) and where the
  capture's hand is at ``t`` (a green ring);
* on the right (40%), the capture in its own frame: every marker or joint (dots), a skeletal capture's
  whole skeleton (thin lines from each joint to its parent), the landmarks' stick figure
  (with a neck from the shoulders' midpoint to the trunk), the last 1.5 s of each hand and the same
  ring, on its own grid.

Both panels have a fixed camera (``azimuth_deg`` about Z, 0 looking along -X at the character's
front; ``elevation_deg`` up; vertical ``fov_deg``) that looks at the centre of the bounding box of
everything drawn in that panel over the whole take, as near as lets all of it fit, so the character
never leaves the frame and walking shows. The capture's azimuth is counted from its own median
facing (from its shoulders), so that both are seen from the same side.

Timing is the capture's own: frame k shows capture time ``t0 + k / fps`` over the method's recorded
body times; body poses are interpolated between their samples (linear positions, normalised linear
quaternions), the capture panel shows the capture frame nearest ``t``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.canonical import TrackRecord
from pipeline.config import VideoConfig
from pipeline.errors import InputError

_SHIFT = 4  # sub-pixel bits for cv2 drawing
_ONE = 1 << _SHIFT
_SIM_FRACTION = 0.6
_TRAIL_S = 1.5
_NEAR = 0.05

# Colours, BGR.
_SKY = (247, 247, 246)
_GROUND = (228, 230, 226)
_GRID_MAJOR = (170, 172, 168)
_GRID_MINOR = (208, 210, 206)
_TITLE_BG = (48, 42, 38)
_TITLE_FG = (245, 245, 245)
_TEXT = (60, 60, 60)
_CAPTURED = (150, 150, 150)
_TARGET = (40, 40, 215)
_TARGET_PAST = (120, 120, 225)
_CAPTURED_NEXT = (195, 195, 195)
_TRAIL = (170, 40, 150)
_TRAIL_OTHER = (0, 120, 245)
_RING = (60, 165, 30)
_MARKER = (175, 140, 105)
_BONE = (70, 62, 56)
_SKELETON = (150, 128, 110)


@dataclass(frozen=True, eq=False)
class _Shape:
    body: int
    kind: str  # capsule | cylinder | sphere | box | ellipsoid
    size: tuple[float, ...]
    transform: np.ndarray  # (4, 4) in the body frame
    bgr: tuple[float, float, float]  # 0..255


@dataclass(eq=False)
class TrackData:
    """What the video is drawn from, read from one ``track.npz``."""

    folder: Path
    capture: str
    methods: dict[str, dict[str, Any]]
    """Per method: ``bodies`` (names), ``body_times`` (F,), ``body_poses`` (F, B, 7) [x y z qx qy qz qw],
    ``times`` (N,), ``end`` {side: (N, 3)}, ``status``, ``error``."""
    shapes: list[dict[str, Any]]
    captured: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    """Per side, the captured end-point path segments ``(times, points)`` in the character's frame."""
    targets: dict[str, list[tuple[np.ndarray, np.ndarray]]]
    capture_time: np.ndarray
    capture_points: np.ndarray
    capture_landmarks: np.ndarray
    landmark_names: list[str]
    landmark_bones: list[tuple[int, int]]
    point_bones: list[tuple[int, int]] = field(default_factory=list)
    """Index pairs into ``capture_points``: a skeletal capture's whole skeleton (empty for markers)."""
    _renderers: dict[VideoConfig, _Renderer] = field(default_factory=dict, repr=False)

    def frame_times(self, settings: VideoConfig) -> np.ndarray:
        """The capture times of the video's frames: ``t0 + k / fps`` for k < round(duration * fps), over the
        capture's own span ``[t0, t0 + duration]``, so that the video lasts as long as the capture (within
        half a frame); before the simulation starts and after it ends the character holds its pose."""
        self._method(settings.method)  # a clear error for a method the file lacks
        ct = self.capture_time
        if len(ct) == 0:
            bt = self.methods[settings.method]["body_times"]
            t0, t1 = float(bt[0]), float(bt[-1])
        else:
            t0, t1 = float(ct[0]), float(ct[-1])
        n = max(1, int(round((t1 - t0) * settings.fps)))
        return t0 + np.arange(n) / settings.fps

    def _method(self, method: str) -> dict[str, Any]:
        if method not in self.methods:
            raise InputError(self.folder, f"track.npz has no method {method!r} (it has {', '.join(self.methods) or 'none'})")
        m = self.methods[method]
        if len(m["body_times"]) == 0:
            raise InputError(self.folder, f"track.npz has no body poses for method {method!r}")
        return m


def load_track(folder: str | Path, record: TrackRecord | None = None) -> TrackData:
    """What the video is drawn from: ``folder/track.npz`` (or ``record``, its content already in memory).
    Raises InputError(folder, reason) for a missing or bad file (:meth:`TrackRecord.load` checks it)."""
    folder = Path(folder)
    r = record if record is not None else TrackRecord.load(folder)
    methods = {
        name: {"bodies": list(m.bodies), "body_times": m.body_times, "body_poses": m.body_poses, "times": m.times,
               "end": dict(m.end_points), "status": m.status, "error": m.error}
        for name, m in r.methods.items()
    }
    f = r.figure
    return TrackData(
        folder=folder, capture=r.capture or folder.name, methods=methods, shapes=list(r.shapes),
        captured={s: list(v) for s, v in r.captured.items()}, targets={s: list(v) for s, v in r.targets.items()},
        capture_time=f.time, capture_points=f.points, capture_landmarks=f.landmarks,
        landmark_names=list(f.landmark_names), landmark_bones=list(f.bones), point_bones=list(f.point_bones),
    )


# ----------------------------------------------------------------------------------------------
# Geometry


def _poses_at(times: np.ndarray, poses: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """Body positions (B, 3) and rotations (B, 3, 3) at ``t``: linear in position, nlerp in rotation."""
    if len(times) == 1:
        p, q = poses[0, :, :3], poses[0, :, 3:]
    else:
        i = int(np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 2))
        dt = times[i + 1] - times[i]
        a = float(np.clip((t - times[i]) / dt, 0.0, 1.0)) if dt > 0 else 0.0
        p = (1 - a) * poses[i, :, :3] + a * poses[i + 1, :, :3]
        q0, q1 = poses[i, :, 3:], poses[i + 1, :, 3:]
        q1 = np.where((np.sum(q0 * q1, axis=-1) < 0)[:, None], -q1, q1)
        q = (1 - a) * q0 + a * q1
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(n > 1e-12, q / np.maximum(n, 1e-12), np.array([0.0, 0.0, 0.0, 1.0]))
    return p, Rotation.from_quat(q).as_matrix()


@dataclass(frozen=True, eq=False)
class _Camera:
    eye: np.ndarray
    target: np.ndarray
    basis: np.ndarray  # rows: right, up, forward (world)
    f: float  # pixels
    cx: float
    cy: float
    w: int
    h: int

    @staticmethod
    def framing(points: np.ndarray, w: int, h: int, s: VideoConfig, pad: float | np.ndarray = 0.1,
                margin: float = 0.92, heading: float = 0.0) -> _Camera:
        """Look at the centre of the points' bounding box from azimuth/elevation (azimuth from
        ``heading``, the yaw of the figure's front), as near as lets every point (with ``pad`` metres
        around it, one for all or one per point) fit in ``margin`` of the panel."""
        az, el = math.radians(s.azimuth_deg) + heading, math.radians(s.elevation_deg)
        toward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        fwd = -toward
        right = np.cross(fwd, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        up = np.cross(right, fwd)
        basis = np.stack([right, up, fwd])
        tv = math.tan(math.radians(s.fov_deg) / 2)
        th = tv * w / h
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pad = np.broadcast_to(np.asarray(pad, dtype=np.float64), (len(pts),))
        ok = np.all(np.isfinite(pts), axis=1)
        pts, pad = pts[ok], pad[ok]
        if len(pts) == 0:
            pts, pad = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.8]]), np.full(2, 0.1)
        if len(pts) > 20000:
            pts, pad = pts[:: len(pts) // 20000 + 1], pad[:: len(pts) // 20000 + 1]
        centre = ((pts - pad[:, None]).min(axis=0) + (pts + pad[:, None]).max(axis=0)) / 2
        c = (pts - centre) @ basis.T
        d = max(
            float(np.max((np.abs(c[:, 0]) + pad) / (th * margin) - c[:, 2])),
            float(np.max((np.abs(c[:, 1]) + pad) / (tv * margin) - c[:, 2])),
            float(np.max(-c[:, 2] + pad)) + 0.3,
            0.5,
        )
        return _Camera(centre - fwd * d, centre, basis, (h / 2) / tv, w / 2, h / 2, w, h)

    def cam(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) - self.eye) @ self.basis.T

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (..., 3) -> pixel coordinates (..., 2) and depth (...)."""
        c = self.cam(p)
        z = c[..., 2]
        zs = np.where(z > _NEAR, z, np.nan)
        uv = np.stack([self.cx + self.f * c[..., 0] / zs, self.cy - self.f * c[..., 1] / zs], axis=-1)
        return uv, z

    def horizon(self) -> float:
        """Image row of the horizon (no roll: a horizontal line)."""
        fwd, up = self.basis[2], self.basis[1]
        hz = np.array([fwd[0], fwd[1], 0.0])
        n = np.linalg.norm(hz)
        if n < 1e-9:
            return -1e9 if fwd[2] < 0 else 1e9
        hz /= n
        return float(self.cy - self.f * (hz @ up) / (hz @ fwd))


def _fix(uv: np.ndarray) -> np.ndarray:
    """Float pixels -> int32 fixed point for cv2 drawing with ``shift=_SHIFT`` (NaN -> far away)."""
    out = np.nan_to_num(np.asarray(uv, dtype=np.float64), nan=-1e5)
    return np.round(np.clip(out, -1e5, 1e5) * _ONE).astype(np.int32)


def _pt(uv: np.ndarray) -> tuple[int, int]:
    return int(round(float(uv[0]) * _ONE)), int(round(float(uv[1]) * _ONE))


def _mix(a: tuple[int, ...], b: tuple[int, ...], t: float) -> tuple[int, int, int]:
    return tuple(int(round(x + (y - x) * t)) for x, y in zip(a, b, strict=True))  # type: ignore[return-value]


def _heading(data: TrackData) -> float:
    """The capture's median facing (yaw of x = y x z, y from the right shoulder to the left, z up),
    so that its camera sees it from the same side as the character; 0 without both shoulders."""
    names = data.landmark_names
    if "left_shoulder" not in names or "right_shoulder" not in names:
        return 0.0
    lm = data.capture_landmarks
    y = lm[:, names.index("left_shoulder")] - lm[:, names.index("right_shoulder")]
    fx, fy = y[:, 1], -y[:, 0]  # (y x z) for z = (0, 0, 1)
    ok = np.isfinite(fx) & np.isfinite(fy) & (np.hypot(fx, fy) > 1e-6)
    if not ok.any():
        return 0.0
    v = np.array([fx[ok], fy[ok]]) / np.hypot(fx[ok], fy[ok])
    m = np.median(v, axis=1)
    return float(math.atan2(m[1], m[0])) if np.hypot(*m) > 1e-6 else 0.0


def _robust_box(points: np.ndarray, q: float = 0.5) -> tuple[np.ndarray, np.ndarray] | None:
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return None
    if q > 0 and len(p) > 50:
        return np.percentile(p, q, axis=0), np.percentile(p, 100 - q, axis=0)
    return p.min(axis=0), p.max(axis=0)


# ----------------------------------------------------------------------------------------------
# Drawing


class _Renderer:
    """Everything that does not change between frames (cameras, backgrounds, projected static
    overlays), made once per (track, settings)."""

    def __init__(self, data: TrackData, s: VideoConfig):
        import cv2

        self.cv2 = cv2
        self.data, self.s = data, s
        m = data._method(s.method)
        self.m = m
        self.others = [k for k, v in data.methods.items() if k != s.method and len(v["times"])]
        self.k = k = min(s.width / 1280, s.height / 720)
        self.title_h = max(22, int(round(40 * k)))
        self.font = cv2.FONT_HERSHEY_SIMPLEX
        W, H = s.width, s.height
        self.sim_w = int(round(W * _SIM_FRACTION))
        self.panel_h = H - self.title_h
        index = {b: i for i, b in enumerate(m["bodies"])}
        self.shapes = []
        for sh in data.shapes:
            if sh.get("body") not in index or sh.get("kind") not in ("capsule", "cylinder", "sphere", "box", "ellipsoid"):
                continue
            rgba = list(sh.get("rgba", (0.8, 0.8, 0.8, 1.0)))
            self.shapes.append(_Shape(index[sh["body"]], sh["kind"], tuple(float(x) for x in sh["size"]),
                                      np.asarray(sh["transform"], dtype=np.float64).reshape(4, 4),
                                      (255 * rgba[2], 255 * rgba[1], 255 * rgba[0])))
        self._shape_body = np.array([sh.body for sh in self.shapes], dtype=int)
        self._shape_R = np.array([sh.transform[:3, :3] for sh in self.shapes]).reshape(-1, 3, 3)
        self._shape_t = np.array([sh.transform[:3, 3] for sh in self.shapes]).reshape(-1, 3)
        # The round shapes (everything but boxes) as tubes: half their length along the local z (0: a sphere),
        # their radius and colour; the boxes' half sizes and colours. _tube_of maps a shape to its tube
        # (j >= 0) or box (-1 - j).
        tubes = [i for i, sh in enumerate(self.shapes) if sh.kind != "box"]
        boxes = [i for i, sh in enumerate(self.shapes) if sh.kind == "box"]
        self._tubes, self._boxes = np.array(tubes, dtype=int), np.array(boxes, dtype=int)
        self._tube_of = np.full(len(self.shapes), -1, dtype=int)
        self._tube_of[self._tubes] = np.arange(len(tubes))
        self._tube_of[self._boxes] = -1 - np.arange(len(boxes))
        self._box_half = np.array([self.shapes[i].size for i in boxes]).reshape(-1, 3) / 2
        self._box_bgr = np.array([self.shapes[i].bgr for i in boxes]).reshape(-1, 3)
        self._tube_half = np.array([self.shapes[i].size[1] / 2 if self.shapes[i].kind in ("capsule", "cylinder")
                                    else 0.0 for i in tubes])
        self._tube_r = np.array([float(np.mean(self.shapes[i].size)) / 2 if self.shapes[i].kind == "ellipsoid"
                                 else self.shapes[i].size[0] for i in tubes])
        self._tube_bgr = np.array([self.shapes[i].bgr for i in tubes]).reshape(-1, 3)

        # Simulated panel: frame every shape over the whole take and the paths drawn.
        bt = m["body_times"]
        sample = np.unique(np.linspace(0, len(bt) - 1, min(len(bt), 200)).round().astype(int))
        extents = [self._shape_extent(float(bt[j])) for j in sample]
        pts = [p for p, _ in extents]
        pads = [r for _, r in extents]
        for segs in list(data.captured.values()) + list(data.targets.values()):
            pts += [p for _, p in segs]
            pads += [np.full(len(p), 0.03) for _, p in segs]
        for e in m["end"].values():
            pts.append(e)
            pads.append(np.full(len(e), 0.03))
        self.sim_cam = _Camera.framing(np.concatenate(pts), self.sim_w, self.panel_h, s, pad=np.concatenate(pads))
        self.sim_floor = 0.0
        self.light = self._light(self.sim_cam)

        # Capture panel: the landmarks and (robustly) every marker over the whole capture.
        cpts = np.concatenate([data.capture_landmarks.reshape(-1, 3), data.capture_points.reshape(-1, 3)])
        cbox = _robust_box(cpts, q=0.5)
        self.cap_floor = min(0.0, float(cbox[0][2])) if cbox is not None else 0.0
        if cbox is not None:  # robustly: a few stray markers should not shrink the figure
            inside = np.all((cpts >= cbox[0] - 0.05) & (cpts <= cbox[1] + 0.05), axis=1)
            cpts = cpts[inside]
        self.cap_w = W - self.sim_w
        self.cap_heading = _heading(data)
        self.cap_cam = _Camera.framing(cpts, self.cap_w, self.panel_h, s, pad=0.06, heading=self.cap_heading)

        # Static overlays, projected once, in cv2's fixed point with their points' finiteness.
        sc = self.sim_cam
        self.cap_paths = [(t[::self._stride(t)], _Path(sc.project(p[::self._stride(t)])[0]))
                          for segs in data.captured.values() for t, p in segs if len(p) > 1]
        self.targets = []  # per segment: times, centres (fixed point) and whether each is drawn
        for segs in data.targets.values():
            for tt, p in segs:
                uv = sc.project(p)[0]
                self.targets.append((tt, [tuple(q) for q in _fix(uv).tolist()], np.isfinite(uv[:, 0]).tolist()))
        self.trails: dict[str, tuple[np.ndarray, int, list[_Path]]] = {}
        for name in [s.method, *self.others]:
            mm = data.methods[name]
            self.trails[name] = (mm["times"], self._stride(mm["times"][:50]),
                                 [_Path(sc.project(e)[0]) for e in mm["end"].values()])
        names = data.landmark_names
        # the stick figure's bones, and a neck from the shoulders' midpoint to the top of the trunk
        self.cap_bones = list(data.landmark_bones)
        self.cap_neck = None
        if "left_shoulder" in names and "right_shoulder" in names:
            top = next((n for n in ("sternum", "spine", "pelvis") if n in names), None)
            if top is not None:
                self.cap_neck = (names.index("left_shoulder"), names.index("right_shoulder"), names.index(top))
        self.cap_hands = {}
        for side in ("left", "right"):
            for nm in (f"{side}_hand", f"{side}_wrist"):
                if nm in names:
                    self.cap_hands[side] = names.index(nm)
                    break
        self.cap_stride = self._stride(data.capture_time[:50])
        self.cap_hand_paths = [_Path(self.cap_cam.project(data.capture_landmarks[:, li])[0])
                               for li in self.cap_hands.values()]
        self.background = self._background()

    def _shape_world(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Every shape's world rotation (S, 3, 3) and origin (S, 3) at ``t``."""
        p, R = _poses_at(self.m["body_times"], self.m["body_poses"], t)
        bR = R[self._shape_body]
        return np.einsum("sij,sjk->sik", bR, self._shape_R), np.einsum("sij,sj->si", bR, self._shape_t) + p[self._shape_body]

    def _shape_extent(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Points that bound every shape at ``t``, each with its radius around it (for framing)."""
        if not self.shapes:
            p, _ = _poses_at(self.m["body_times"], self.m["body_poses"], t)
            return p, np.full(len(p), 0.1)
        SR, St = self._shape_world(t)
        pts, pads = [], []
        for i, sh in enumerate(self.shapes):
            if sh.kind in ("capsule", "cylinder"):
                a = SR[i][:, 2] * sh.size[1] / 2
                pts += [St[i] - a, St[i] + a]
                pads += [sh.size[0]] * 2
            elif sh.kind == "box":
                c = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * np.asarray(sh.size) / 2
                pts += list(c @ SR[i].T + St[i])
                pads += [0.0] * 8
            else:
                pts.append(St[i])
                pads.append(sh.size[0] if sh.kind == "sphere" else float(np.max(sh.size)) / 2)
        return np.array(pts), np.array(pads) + 0.01

    @staticmethod
    def _stride(t: np.ndarray) -> int:
        if len(t) < 3:
            return 1
        dt = float(np.median(np.diff(t)))
        return max(1, int(round((1 / 60) / dt))) if dt > 0 else 1

    @staticmethod
    def _light(cam: _Camera) -> np.ndarray:
        right, up, fwd = cam.basis
        lv = -0.45 * right + 0.75 * up - 0.55 * fwd
        return lv / np.linalg.norm(lv)

    # -- static layers -----------------------------------------------------------------------

    def _background(self) -> np.ndarray:
        cv2, s = self.cv2, self.s
        img = np.empty((s.height, s.width, 3), np.uint8)
        sim = img[self.title_h:, :self.sim_w]
        cap = img[self.title_h:, self.sim_w:]
        for view, cam, floor in ((sim, self.sim_cam, self.sim_floor), (cap, self.cap_cam, self.cap_floor)):
            view[:] = _SKY
            hz = int(np.clip(math.ceil(cam.horizon()), 0, cam.h))
            view[hz:] = _GROUND
            self._grid(view, cam, floor)
        cv2.line(img, (self.sim_w, self.title_h), (self.sim_w, s.height), (190, 190, 190), max(1, int(round(self.k))),
                 cv2.LINE_AA)
        img[:self.title_h] = _TITLE_BG
        # Title: name and method (the time is drawn per frame).
        ty = int(self.title_h * 0.66)
        fs = 0.62 * self.k
        cv2.putText(img, self.data.capture, (int(12 * self.k), ty), self.font, fs, _TITLE_FG,
                    max(1, int(round(1.4 * self.k))), cv2.LINE_AA)
        meth = f"method: {self.s.method}"
        if self.m["status"] != "ok":
            meth += f" ({self.m['status']})"
        if self.others:
            meth += f"   vs {', '.join(self.others)} (thin)"
        (tw, _), _ = cv2.getTextSize(meth, self.font, fs, 1)
        cv2.putText(img, meth, (int(s.width * 0.5 - tw / 2), ty), self.font, fs, _TITLE_FG, 1, cv2.LINE_AA)
        # Panel captions.
        self._text(sim, f"simulated character ({self.s.method})", (10, 22), 0.55)
        self._text(cap, "capture (its own frame, seen from the same side)", (10, 22), 0.55)
        self._legend(sim)
        return img

    def _text(self, img, txt, xy, scale, colour=_TEXT, thick=1):
        k = self.k
        self.cv2.putText(img, txt, (int(xy[0] * k), int(xy[1] * k)), self.font, scale * k, colour,
                         max(1, int(round(thick * k))), self.cv2.LINE_AA)

    def _legend(self, img) -> None:
        cv2, k = self.cv2, self.k
        items: list[tuple[str, str, tuple[int, int, int]]] = [
            ("line", f"captured hand path, t +- {_TRAIL_S:g} s", _CAPTURED),
            ("dot", f"targets, t +- {_TRAIL_S:g} s", _TARGET),
            ("trail", f"{self.s.method} hand, last {_TRAIL_S:g} s", _TRAIL),
        ]
        items += [("thin", f"{o} hand, last {_TRAIL_S:g} s", _TRAIL_OTHER) for o in self.others]
        items.append(("ring", "captured hand now", _RING))
        lh = int(round(19 * k))
        y0 = img.shape[0] - int(round(10 * k)) - lh * (len(items) - 1)
        x0 = int(round(14 * k))
        for i, (kind, label, col) in enumerate(items):
            y = y0 + i * lh
            a, b = (x0, y - int(4 * k)), (x0 + int(24 * k), y - int(4 * k))
            if kind == "line":
                cv2.line(img, a, b, col, 1, cv2.LINE_AA)
            elif kind == "trail":
                cv2.line(img, a, b, col, max(1, int(round(2.5 * k))), cv2.LINE_AA)
            elif kind == "thin":
                cv2.line(img, a, b, col, max(1, int(round(1.2 * k))), cv2.LINE_AA)
            elif kind == "dot":
                cv2.circle(img, ((a[0] + b[0]) // 2, a[1]), max(2, int(round(3.5 * k))), col, -1, cv2.LINE_AA)
            else:
                cv2.circle(img, ((a[0] + b[0]) // 2, a[1]), max(3, int(round(6 * k))), col, max(1, int(round(2 * k))),
                           cv2.LINE_AA)
            cv2.putText(img, label, (x0 + int(32 * k), y), self.font, 0.45 * k, _TEXT, 1, cv2.LINE_AA)

    def _grid(self, img, cam: _Camera, z: float) -> None:
        """1 m lines (darker) and 0.25 m lines on the plane ``z`` around the camera's target, fading
        out with distance; segments clipped at the near plane."""
        cv2 = self.cv2
        ox, oy = math.floor(float(cam.target[0])), math.floor(float(cam.target[1]))
        half = 7.0
        step = 0.25
        n = int(half / step)
        piece = 0.25
        for major in (False, True):
            for i in range(-n, n + 1):
                v = i * step
                is_major = abs(v - round(v)) < 1e-9
                if is_major != major:
                    continue
                base = _GRID_MAJOR if major else _GRID_MINOR
                for axis in (0, 1):
                    ts = np.arange(-half, half + 1e-9, piece)
                    pts = np.zeros((len(ts), 3))
                    pts[:, axis] = ts + (ox if axis == 0 else oy)
                    pts[:, 1 - axis] = v + (oy if axis == 0 else ox)
                    pts[:, 2] = z
                    uv, depth = cam.project(pts)
                    for j in range(len(ts) - 1):
                        if not (depth[j] > _NEAR and depth[j + 1] > _NEAR):
                            continue
                        r = math.hypot(ts[j] + piece / 2, v) / half
                        fade = min(1.0, max(0.0, (r - 0.45) / 0.55))
                        col = _mix(base, _GROUND, fade)
                        if fade >= 1.0:
                            continue
                        cv2.line(img, _pt(uv[j]), _pt(uv[j + 1]), col, 1, cv2.LINE_AA, _SHIFT)

    # -- per frame ------------------------------------------------------------------------------

    def frame(self, t: float, out: np.ndarray | None = None) -> np.ndarray:
        """The frame at capture time ``t``, drawn into ``out`` (a frame-sized uint8 array) if given: a video
        reuses one buffer rather than have every frame's 2.7 MB allocated and its pages faulted in."""
        if out is None:
            img = self.background.copy()
        else:
            img = out
            np.copyto(img, self.background)
        sim = img[self.title_h:, :self.sim_w]
        cap = img[self.title_h:, self.sim_w:]
        self._draw_character(sim, t)
        self._draw_sim_overlays(sim, t)
        self._draw_capture(cap, t)
        cv2, k = self.cv2, self.k
        label = f"t = {t:.2f} s"
        fs = 0.62 * k
        (tw, _), _ = cv2.getTextSize(label, self.font, fs, 1)
        cv2.putText(img, label, (self.s.width - tw - int(14 * k), int(self.title_h * 0.66)), self.font, fs, _TITLE_FG,
                    max(1, int(round(1.4 * k))), cv2.LINE_AA)
        return img

    def _draw_character(self, img, t: float) -> None:
        if not self.shapes:
            return
        cv2, cam = self.cv2, self.sim_cam
        SR, St = self._shape_world(t)
        depth = (St - cam.eye) @ cam.basis[2]
        strokes = self._tube_strokes(SR[self._tubes], St[self._tubes]) if len(self._tubes) else []
        faces = self._box_faces(SR[self._boxes], St[self._boxes]) if len(self._boxes) else []
        for i in np.argsort(-depth).tolist():
            if not depth[i] > _NEAR:  # also NaN (a diverged run)
                continue
            j = self._tube_of[i]
            if j < 0:
                for quad, fill, edge in faces[-1 - j]:
                    cv2.fillConvexPoly(img, quad, fill, cv2.LINE_AA, _SHIFT)
                    cv2.polylines(img, [quad], True, edge, 1, cv2.LINE_AA, _SHIFT)
                continue
            for c1, r1, c2, r2, quad, col in strokes[j]:
                cv2.circle(img, c1, r1, col, -1, cv2.LINE_AA, _SHIFT)
                if quad is not None:
                    cv2.circle(img, c2, r2, col, -1, cv2.LINE_AA, _SHIFT)
                    cv2.fillConvexPoly(img, quad, col, cv2.LINE_AA, _SHIFT)

    # The nested strokes of a tube's shading, from the dark rim to the lit side: (width fraction, where
    # across the width its shade is taken, relative to the lit peak); the last one is the highlight.
    _LEVELS_W = np.array([1.0, 0.68, 0.34])
    _LEVELS_AT = np.array([-0.8, -0.2, 0.0])

    def _tube_strokes(self, R: np.ndarray, c: np.ndarray):
        """Every tube's strokes (T tubes at rotations ``R`` (T, 3, 3) and centres ``c`` (T, 3)): a capsule
        (or sphere) of radius r shaded across its width by a Lambert light as three nested filled strokes,
        each the silhouette of two discs joined by their tangent quad; one stroke where the tube is under
        2 px wide. All in numpy over the tubes at once (per tube it was most of the drawing's time).

        Returns per tube its strokes (none where an end is behind the near plane or not finite), each
        ``(centre1, radius1, centre2, radius2, quad or None, bgr)`` in cv2's fixed point (``_SHIFT``)."""
        cam, L = self.sim_cam, self.light
        a = R[:, :, 2]
        ends = c[:, None, :] + np.array([-1.0, 1.0])[None, :, None] * (a * self._tube_half[:, None])[:, None, :]
        cc = (ends - cam.eye) @ cam.basis.T  # (T, 2, 3)
        z = cc[..., 2]
        seen = np.all(z > _NEAR, axis=1)
        z = np.where(seen[:, None], z, 1.0)
        uv = np.stack([cam.cx + cam.f * cc[..., 0] / z, cam.cy - cam.f * cc[..., 1] / z], axis=-1)  # (T, 2, 2)
        rad = cam.f * self._tube_r[:, None] / z  # (T, 2) pixels
        view = cam.eye - c
        view /= np.linalg.norm(view, axis=1, keepdims=True)
        # n: the normal facing the camera; b: across the tube, towards the light
        long = self._tube_half > 5e-10
        n = view - np.sum(view * a, axis=1, keepdims=True) * a
        nn = np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where(long[:, None] & (nn > 1e-6), n / np.maximum(nn, 1e-12), view)
        b_sphere = L - (view @ L)[:, None] * view
        b_sphere = np.where(np.linalg.norm(b_sphere, axis=1, keepdims=True) < 1e-9, cam.basis[0], b_sphere)
        b = np.where(long[:, None], np.cross(a, n), b_sphere)
        bn = np.linalg.norm(b, axis=1, keepdims=True)
        b = np.where(bn > 1e-9, b / np.maximum(bn, 1e-12), cam.basis[0])
        b = np.where((b @ L < 0)[:, None], -b, b)
        ln, lb = n @ L, b @ L
        sd = np.stack([b @ cam.basis[0], -(b @ cam.basis[1])], axis=1)  # b on screen
        sn = np.linalg.norm(sd, axis=1, keepdims=True)
        sd = np.where(sn > 1e-9, sd / np.maximum(sn, 1e-12), np.array([-1.0, 0.0]))
        h = np.hypot(ln, lb)
        peak = np.where(h > 1e-9, np.minimum(0.85, lb / np.maximum(h, 1e-12)), 0.0)

        def shade(sv: np.ndarray) -> np.ndarray:
            sv = np.clip(sv, -1.0, 1.0)
            return 0.36 + 0.72 * np.maximum(0.0, np.sqrt(1 - sv * sv) * ln[:, None] + sv * lb[:, None])

        w = self._LEVELS_W
        at = peak[:, None] * (1 - w)  # (T, 3): each stroke's offset across the width
        k = shade(at + self._LEVELS_AT * w)
        k[:, 2] = shade(peak[:, None])[:, 0] + 0.05
        thin = np.max(rad, axis=1) < 2.0  # one stroke, unshifted, shaded halfway to the peak
        at[thin, 0] = 0.0
        k[thin, 0] = shade(peak[:, None] * 0.5)[thin, 0]
        centre = uv[:, None, :, :] + (sd[:, None, None, :] * at[:, :, None, None]) * rad[:, None, :, None]  # (T,3,2,2)
        r = rad[:, None, :] * w[None, :, None]  # (T, 3, 2)
        d = centre[:, :, 1] - centre[:, :, 0]
        length = np.hypot(d[..., 0], d[..., 1])
        perp = np.stack([-d[..., 1], d[..., 0]], axis=-1) / np.maximum(length, 1e-6)[..., None]
        u1, u2 = centre[:, :, 0], centre[:, :, 1]
        p1, p2 = perp * r[..., 0:1], perp * r[..., 1:2]
        quads = np.stack([u1 + p1, u2 + p2, u2 - p2, u1 - p1], axis=2)  # (T, 3, 4, 2)
        fixed = np.round(np.clip(centre, -1e5, 1e5) * _ONE).astype(np.int64).tolist()
        radii = (r * _ONE).astype(np.int64).tolist()
        joined = (length > 1e-6).tolist()  # else a disc (the second disc and the quad would add nothing)
        colours = np.clip(self._tube_bgr[:, None, :] * k[:, :, None], 0.0, 255.0).astype(np.int64).tolist()
        quads = np.round(np.clip(quads, -1e5, 1e5) * _ONE).astype(np.int32)
        drawn = (seen & np.all(np.isfinite(centre), axis=(1, 2, 3))).tolist()
        return [[(tuple(fixed[j][m][0]), radii[j][m][0], tuple(fixed[j][m][1]), radii[j][m][1],
                  quads[j, m] if joined[j][m] else None, tuple(colours[j][m])) for m in range(1 if thin[j] else 3)]
                if drawn[j] else [] for j in range(len(c))]

    _BOX_CORNERS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)
    # faces as corner indices (x, y, z bits) in a consistent winding; their outward normals are
    # _BOX_SIGN * the box's axis _BOX_AXIS
    _BOX_FACES = np.array([(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)])
    _BOX_AXIS = np.array([0, 0, 1, 1, 2, 2])
    _BOX_SIGN = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0])

    def _box_faces(self, R: np.ndarray, c: np.ndarray) -> list[list[tuple[np.ndarray, tuple, tuple]]]:
        """Every box's faces seen from the camera (B boxes at rotations ``R`` (B, 3, 3) and centres ``c``
        (B, 3); none for a box with a corner behind the near plane), each ``(quad, fill bgr, edge bgr)``:
        flat-shaded by the light, outlined darker."""
        cam, L = self.sim_cam, self.light
        wc = np.einsum("bkj,bij->bki", self._BOX_CORNERS * self._box_half[:, None, :], R) + c[:, None, :]  # (B, 8, 3)
        uv, d = cam.project(wc)
        fuv = _fix(uv)
        normals = np.swapaxes(R[:, :, self._BOX_AXIS], 1, 2) * self._BOX_SIGN[:, None]  # (B, 6, 3)
        seen = np.sum(normals * (cam.eye - wc[:, self._BOX_FACES].mean(axis=2)), axis=2) > 0
        fill = np.clip(self._box_bgr[:, None, :] * (0.36 + 0.72 * np.maximum(0.0, normals @ L))[..., None], 0.0, 255.0)
        fill = fill.astype(np.int64).tolist()
        edge = np.clip(self._box_bgr * 0.55, 0.0, 255.0).astype(np.int64).tolist()
        return [[(fuv[b, self._BOX_FACES[f]], tuple(fill[b][f]), tuple(edge[b])) for f in np.flatnonzero(seen[b]).tolist()]
                if np.all(d[b] > _NEAR) else [] for b in range(len(c))]

    def _draw_sim_overlays(self, img, t: float) -> None:
        cv2, k = self.cv2, self.k
        # the captured path and the targets within t +- 1.5 s (the past darker)
        thin = max(1, int(round(1.3 * k)))
        for tt, path in self.cap_paths:
            for lo, hi, col in ((t - _TRAIL_S, t, _CAPTURED), (t, t + _TRAIL_S, _CAPTURED_NEXT)):
                i0, i1 = int(np.searchsorted(tt, lo)), int(np.searchsorted(tt, hi, side="right"))
                path.draw(cv2, img, max(0, i0 - 1), min(len(tt), i1 + 1), col, thin)
        rb = int(max(2.0, 3.2 * k) * _ONE)
        for tt, centres, drawn in self.targets:
            i0, i1 = int(np.searchsorted(tt, t - _TRAIL_S)), int(np.searchsorted(tt, t + _TRAIL_S, side="right"))
            now = int(np.searchsorted(tt, t))  # the first target at or after t
            for j in range(i0, i1):
                if drawn[j]:
                    cv2.circle(img, centres[j], rb, _TARGET if j >= now else _TARGET_PAST, -1, cv2.LINE_AA, _SHIFT)
        # other methods first (thin), then the drawn method
        for name in [*self.others, self.s.method]:
            times, step, paths = self.trails[name]
            main = name == self.s.method
            colour = _TRAIL if main else _TRAIL_OTHER
            thick = max(1, int(round((2.6 if main else 1.2) * k)))
            for path in paths:
                self._trail(img, times, step, path, t, colour, thick, dot=main)
        # the capture's hand now, in the character's frame
        for segs in self.data.captured.values():
            for tt, p in segs:
                if len(tt) and tt[0] <= t <= tt[-1]:
                    q = np.array([np.interp(t, tt, p[:, i]) for i in range(3)])
                    uv, d = self.sim_cam.project(q)
                    if d > _NEAR:
                        cv2.circle(img, _pt(uv), int(max(4.0, 8 * k) * _ONE), _RING, max(1, int(round(2 * k))),
                                   cv2.LINE_AA, _SHIFT)

    _FADE_CHUNKS = 6

    def _trail(self, img, times: np.ndarray, step: int, path: _Path, t: float, colour, thick: int, dot: bool) -> None:
        """The last 1.5 s of an end point's path, every ``step``-th sample and the last, in six pieces
        fading from the sky's colour (the oldest) to ``colour``; ``dot``: a dot where it is now."""
        cv2 = self.cv2
        if len(times) == 0 or t < times[0]:
            return
        i1 = int(np.searchsorted(times, t, side="right"))
        i0 = int(np.searchsorted(times, t - _TRAIL_S, side="left"))
        idx = np.arange(i0, i1, step)
        if len(idx) == 0 or idx[-1] != i1 - 1:
            idx = np.append(idx, i1 - 1)
        idx = idx[path.finite[idx]]
        if len(idx) >= 2:
            tt, pts = times[idx], path.fixed[idx]
            edges = np.linspace(t - _TRAIL_S, t, self._FADE_CHUNKS + 1)
            # chunk c: the points with edges[c] <= time <= edges[c + 1], and the one before (to join it up)
            first = np.searchsorted(tt, edges[:-1], side="left").tolist()
            end = np.searchsorted(tt, edges[1:], side="right").tolist()
            for c in range(self._FADE_CHUNKS):
                lo, hi = max(0, first[c] - 1), end[c]
                if end[c] > first[c] and hi - lo >= 2:
                    col = _mix(_SKY, colour, 0.25 + 0.75 * (c + 1) / self._FADE_CHUNKS)
                    cv2.polylines(img, [pts[lo:hi]], False, col, thick, cv2.LINE_AA, _SHIFT)
        if dot and len(idx):
            cv2.circle(img, tuple(path.fixed[idx[-1]].tolist()), int(max(2.5, 4.5 * self.k) * _ONE), colour, -1,
                       cv2.LINE_AA, _SHIFT)

    def _draw_capture(self, img, t: float) -> None:
        cv2, k, d = self.cv2, self.k, self.data
        ct = d.capture_time
        if len(ct) == 0:
            return
        i = int(np.clip(np.searchsorted(ct, t), 0, len(ct) - 1))
        if i > 0 and abs(ct[i - 1] - t) <= abs(ct[i] - t):
            i -= 1
        cam = self.cap_cam
        # hand trails (last 1.5 s)
        j0 = int(np.searchsorted(ct, ct[i] - _TRAIL_S))
        for path in self.cap_hand_paths:
            path.draw(cv2, img, j0, i + 1, _mix(_SKY, _RING, 0.55), max(1, int(round(1.5 * k))), self.cap_stride)
        uv = cam.project(d.capture_points[i])[0]
        pts, ok = _fix(uv), np.isfinite(uv[:, 0])
        if d.point_bones:
            # The whole skeleton (a BVH's every joint), thinner and paler than the landmarks' figure on it.
            bones = np.asarray(d.point_bones)
            bones = bones[ok[bones[:, 0]] & ok[bones[:, 1]]]
            if len(bones):
                cv2.polylines(img, pts[bones], False, _SKELETON, max(1, int(round(1.5 * k))), cv2.LINE_AA, _SHIFT)
        rm = int(max(1.5, 2.6 * k) * _ONE)
        for p in pts[ok].tolist():
            cv2.circle(img, p, rm, _MARKER, -1, cv2.LINE_AA, _SHIFT)
        w = d.capture_landmarks[i]
        uv = cam.project(w)[0]
        lm, ok = _fix(uv), np.isfinite(uv[:, 0])
        th = max(1, int(round(3 * k)))
        segs = [lm[[a, b]] for a, b in self.cap_bones if ok[a] and ok[b]]
        if self.cap_neck is not None:
            ls, rs, top = self.cap_neck
            if np.all(np.isfinite(w[[ls, rs, top]])):
                mid = cam.project((w[ls] + w[rs]) / 2)[0]
                if np.all(np.isfinite(mid)):
                    segs.append(np.stack([_fix(mid), lm[top]]))
        if segs:
            cv2.polylines(img, segs, False, _BONE, th, cv2.LINE_AA, _SHIFT)
        rj = int(max(2.0, 3.5 * k) * _ONE)
        for p in lm[ok].tolist():
            cv2.circle(img, p, rj, _BONE, -1, cv2.LINE_AA, _SHIFT)
        for li in self.cap_hands.values():
            if ok[li]:
                cv2.circle(img, tuple(lm[li].tolist()), int(max(4.0, 8 * k) * _ONE), _RING, max(1, int(round(2 * k))),
                           cv2.LINE_AA, _SHIFT)


class _Path:
    """A projected path ``(N, 2)`` pixels (NaN where it is missing or behind the camera), kept in cv2's
    fixed point with its points' finiteness, so that a frame draws a piece of it without converting it."""

    def __init__(self, uv: np.ndarray):
        self.finite = np.isfinite(uv[:, 0]) & np.isfinite(uv[:, 1])
        self.fixed = _fix(uv)
        self._bad = np.concatenate([[0], np.cumsum(~self.finite)])  # missing points before each index

    def draw(self, cv2, img, i0: int, i1: int, colour, thick: int, step: int = 1) -> None:
        """Points ``i0:i1:step`` as a polyline, broken where points are missing."""
        if i1 - i0 < 2:
            return
        if self._bad[i1] == self._bad[i0]:  # none missing (the usual case)
            parts = [np.ascontiguousarray(self.fixed[i0:i1:step])]
        else:
            ok = self.finite[i0:i1:step]
            pts = self.fixed[i0:i1:step]
            runs = np.split(np.arange(len(ok)), np.flatnonzero(np.diff(ok.astype(np.int8))) + 1)
            parts = [pts[r] for r in runs if ok[r[0]]]
        parts = [p for p in parts if len(p) >= 2]
        if parts:
            cv2.polylines(img, parts, False, colour, thick, cv2.LINE_AA, _SHIFT)


def _renderer(data: TrackData, settings: VideoConfig) -> _Renderer:
    r = data._renderers.get(settings)
    if r is None:
        r = data._renderers[settings] = _Renderer(data, settings)
    return r


def render_frame(data: TrackData, settings: VideoConfig, t: float, out: np.ndarray | None = None) -> np.ndarray:
    """The video's frame at capture time ``t``: ``(height, width, 3)`` uint8, BGR (drawn into ``out``, such
    an array, if given)."""
    return _renderer(data, settings).frame(float(t), out)


def render_video(folder: str | Path, settings: VideoConfig | None = None,
                 progress: Callable[[int, int], None] | None = None, *,
                 record: TrackRecord | None = None) -> dict[str, Path]:
    """Render ``folder/video.<fmt>`` for each of ``settings.formats`` (webm: VP9, mp4: H.264; both play in
    browsers; :mod:`pipeline.viz.encode`) from
    ``folder/track.npz`` (or ``record``, its content), atomically (a temporary name in the same folder,
    then a rename).

    Returns ``{fmt: path}``. Raises InputError(folder, reason) for a missing or bad ``track.npz``,
    RuntimeError naming the codec where FFmpeg cannot open its encoder. ``progress(done, total)``
    is called every few frames and at the end.
    """
    settings = VideoConfig() if settings is None else settings
    from pipeline.viz.encode import FORMATS, VideoWriters

    folder = Path(folder)
    data = load_track(folder, record)
    times = data.frame_times(settings)
    renderer = _renderer(data, settings)
    if not os.access(folder, os.W_OK):
        raise PermissionError(f"{folder}: cannot write the video here")
    tmps = {fmt: folder / f".video.{os.getpid()}.tmp.{fmt}" for fmt in settings.formats}
    finals = {fmt: folder / f"video.{fmt}" for fmt in settings.formats}
    try:
        try:
            with VideoWriters(tmps, settings.fps, (settings.width, settings.height)) as writers:
                total = len(times)
                buffer = np.empty_like(renderer.background)
                for k, t in enumerate(times):
                    writers.write(renderer.frame(float(t), buffer))
                    if progress is not None and ((k + 1) % 10 == 0 or k + 1 == total):
                        progress(k + 1, total)
        except RuntimeError as exc:
            raise RuntimeError(f"{folder}: {exc}") from exc
        for fmt in settings.formats:
            if not tmps[fmt].is_file() or tmps[fmt].stat().st_size == 0:
                raise RuntimeError(f"{folder}: the {FORMATS[fmt][3]} encoder wrote nothing for video.{fmt}")
        for fmt in settings.formats:
            os.replace(tmps[fmt], finals[fmt])
        return dict(finals)
    finally:
        for p in tmps.values():
            try:
                p.unlink()
            except FileNotFoundError:
                pass
