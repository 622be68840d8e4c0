"""2D keypoint sequences as queries: OpenPose JSON and .npz readers, layouts, Human3.6M mapping.

Inputs (`read_keypoints(path_or_items)`):
  * OpenPose JSON: a folder of per-frame ``*_keypoints.json`` files, a ``.zip`` of them, one
    such ``.json`` file, or a list of paths / (name, bytes) pairs. Frames are ordered by file
    name (OpenPose numbers them). Each file's ``people[i].pose_keypoints_2d`` is
    [x, y, c] * J with J = 25 (BODY_25) or 18 (COCO-18; 17 = COCO-17 also accepted); c == 0
    means "not detected". With several people, the first frame takes the largest person and
    later frames the person nearest the previous choice (so the query follows one person);
    ``people: []`` is a gap.
  * ``.npz``: ``keypoints`` [F, J, 2] (or [F, J, 3] with a confidence column) in image pixels,
    optional ``joint_names`` (names as in any layout below) or ``layout`` (one of LAYOUTS),
    ``fps``, ``width``, ``height``, ``confidence`` [F, J]. NaN = missing.
No image size is stored in OpenPose JSON; pass width/height if known (else the lifter's
normalisation fits the skeleton into a virtual frame, see lift.py).

`to_h36m16(kp)` maps any layout to the lifter's 16 Human3.6M joints:
  Hip = mid-hips (BODY_25 MidHip when present), Thorax = mid-shoulders (OpenPose "Neck" when
  the shoulders are missing), Spine = midpoint of Hip and Thorax, Head (head top) =
  Thorax + 1.5 x (face - Thorax) with face = mid-ears when both are seen, else the nose (H36M's
  head joint is the top of the head, about half again as far from the thorax as the face);
  the limbs map by name (ankle -> "Foot").
"""

from __future__ import annotations

import io
import json
import re
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..motion import MotionError
from ..readers.base import check_regular_file, read_regular_file

__all__ = [
    "LAYOUTS",
    "H36M16",
    "Keypoints2D",
    "read_keypoints",
    "read_openpose",
    "read_keypoints_npz",
    "to_h36m16",
    "KeypointLimits",
]

H36M16 = (
    "Hip", "RHip", "RKnee", "RFoot", "LHip", "LKnee", "LFoot", "Spine", "Thorax", "Head",
    "LShoulder", "LElbow", "LWrist", "RShoulder", "RElbow", "RWrist",
)  # fmt: skip

_BODY25 = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
    "left_wrist", "mid_hip", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee",
    "left_ankle", "right_eye", "left_eye", "right_ear", "left_ear", "left_big_toe",
    "left_small_toe", "left_heel", "right_big_toe", "right_small_toe", "right_heel",
)  # fmt: skip
_COCO18 = (
    "nose", "neck", "right_shoulder", "right_elbow", "right_wrist", "left_shoulder", "left_elbow",
    "left_wrist", "right_hip", "right_knee", "right_ankle", "left_hip", "left_knee", "left_ankle",
    "right_eye", "left_eye", "right_ear", "left_ear",
)  # fmt: skip
_COCO17 = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip


def _blazepose33():
    from .smoothing import BLAZEPOSE_NAMES

    return BLAZEPOSE_NAMES


LAYOUTS = {
    "body25": _BODY25,
    "coco18": _COCO18,
    "coco17": _COCO17,
    "blazepose33": None,  # filled lazily (smoothing.BLAZEPOSE_NAMES)
    "h36m16": H36M16,
}
_BY_COUNT = {25: "body25", 18: "coco18", 17: "coco17", 33: "blazepose33", 16: "h36m16"}


def layout_names(layout: str) -> tuple[str, ...]:
    if layout not in LAYOUTS:
        raise MotionError("parse_error", f"unknown keypoint layout {layout!r} (one of {', '.join(LAYOUTS)})")
    return _blazepose33() if layout == "blazepose33" else LAYOUTS[layout]


@dataclass(frozen=True)
class KeypointLimits:
    max_file_bytes: int = 64 * 2**20  # one JSON / npz
    max_frames: int = 100_000
    max_members: int = 100_000
    max_decompressed_bytes: int = 2 * 2**30
    max_people: int = 100
    max_joints: int = 512
    max_array_values: int = 16_000_000  # elements of any one .npz array (from its .npy header, before loading;
    #   128 MB as float64; 100k frames x 33 joints x 3 is 9.9M)


@dataclass
class Keypoints2D:
    """xy [F, J, 2] image pixels (NaN = missing), joint names, and what is known of the video."""

    xy: np.ndarray
    joint_names: tuple[str, ...]
    fps: float
    width: float | None = None
    height: float | None = None
    source: str = ""
    layout: str = ""
    notes: tuple = ()

    @property
    def frame_count(self) -> int:
        return int(self.xy.shape[0])


def _norm(s: str) -> str:
    return re.sub(r"[^0-9a-z]", "", str(s).lower())


# ---------------------------------------------------------------- OpenPose JSON

def _people_arrays(doc, name: str, limits: KeypointLimits) -> list[np.ndarray]:
    if not isinstance(doc, dict) or "people" not in doc or not isinstance(doc["people"], list):
        raise MotionError("parse_error", f"{name}: not an OpenPose keypoints JSON (no 'people' list)")
    people = doc["people"]
    if len(people) > limits.max_people:
        raise MotionError("limit_exceeded", f"{name}: {len(people)} people exceed {limits.max_people}")
    out = []
    for p in people:
        k = p.get("pose_keypoints_2d") if isinstance(p, dict) else None
        if not k:
            continue
        a = np.asarray(k, dtype=np.float64).reshape(-1)
        if a.size % 3 or a.size // 3 not in (25, 18, 17):
            raise MotionError("parse_error", f"{name}: pose_keypoints_2d has {a.size} values (expected 3 x 25, 18 or 17)")
        a = a.reshape(-1, 3)
        a[a[:, 2] <= 0, :2] = np.nan
        out.append(a)
    return out


def _pick_person(people: list[np.ndarray], prev_centre):
    if not people:
        return None
    def centre(a):
        with np.errstate(all="ignore"):
            return np.nanmean(a[:, :2], axis=0)
    if prev_centre is None or not np.isfinite(prev_centre).all():
        def area(a):
            xy = a[np.isfinite(a[:, 0]), :2]
            return 0.0 if len(xy) < 2 else float(np.prod(xy.max(0) - xy.min(0)))
        return max(people, key=area)
    return min(people, key=lambda a: float(np.nansum((centre(a) - prev_centre) ** 2)) if np.isfinite(centre(a)).all() else np.inf)


def _openpose_items(src, limits: KeypointLimits):
    """(name, bytes) per frame file, sorted by name."""
    if isinstance(src, (list, tuple)):
        items = []
        for it in src:
            if isinstance(it, (tuple, list)) and len(it) == 2:
                items.append((str(it[0]), bytes(it[1])))
            else:
                items.append((str(it), _read_file(it, limits)))
        return sorted(items, key=lambda t: t[0])
    p = Path(src)
    if p.is_dir():
        files = sorted(p.glob("*_keypoints.json")) or sorted(p.glob("*.json"))
        if len(files) > limits.max_members:
            raise MotionError("limit_exceeded", f"{p}: {len(files)} files exceed {limits.max_members}")
        return [(str(f), _read_file(f, limits)) for f in files]  # regular files only: a FIFO never blocks
    if p.suffix.lower() == ".zip":
        check_regular_file(str(p))
        try:
            zf = zipfile.ZipFile(p)
        except (zipfile.BadZipFile, OSError) as exc:
            raise MotionError("parse_error", f"{p}: not a zip file ({exc})") from exc
        with zf:
            infos = [i for i in zf.infolist() if not i.is_dir() and i.filename.lower().endswith(".json")]
            if len(infos) > limits.max_members:
                raise MotionError("limit_exceeded", f"{p}: {len(infos)} members exceed {limits.max_members}")
            total = 0
            items = []
            for i in sorted(infos, key=lambda i: i.filename):
                if i.file_size > limits.max_file_bytes:
                    raise MotionError("limit_exceeded", f"{p}/{i.filename}: over {limits.max_file_bytes} bytes")
                total += i.file_size
                if total > limits.max_decompressed_bytes:
                    raise MotionError("limit_exceeded", f"{p}: decompressed size over {limits.max_decompressed_bytes}")
                items.append((f"{p}/{i.filename}", zf.read(i)))
            return items
    return [(str(p), _read_file(p, limits))]


def _read_file(path, limits: KeypointLimits) -> bytes:
    return read_regular_file(str(path), limits.max_file_bytes)


def read_openpose(src, *, fps: float = 30.0, width=None, height=None, limits: KeypointLimits | None = None) -> Keypoints2D:
    limits = limits or KeypointLimits()
    items = _openpose_items(src, limits)
    name = str(src) if not isinstance(src, (list, tuple)) else (items[0][0] if items else "<list>")
    if not items:
        raise MotionError("empty", f"{name}: no OpenPose *_keypoints.json frames")
    if len(items) > limits.max_frames:
        raise MotionError("limit_exceeded", f"{name}: {len(items)} frames exceed {limits.max_frames}")
    frames, count, prev = [], None, None
    for n, data in items:
        try:
            doc = json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise MotionError("parse_error", f"{n}: invalid JSON ({exc})") from exc
        a = _pick_person(_people_arrays(doc, n, limits), prev)
        if a is not None:
            if count is None:
                count = a.shape[0]
            elif a.shape[0] != count:
                raise MotionError("parse_error", f"{n}: {a.shape[0]} keypoints after {count} in earlier frames")
            with np.errstate(all="ignore"):
                c = np.nanmean(a[:, :2], axis=0)
            prev = c if np.isfinite(c).all() else prev
        frames.append(a)
    if count is None:
        raise MotionError("no_motion", f"{name}: no person in any of the {len(frames)} frames")
    xy = np.stack([f[:, :2] if f is not None else np.full((count, 2), np.nan) for f in frames])
    layout = _BY_COUNT[count]
    return Keypoints2D(xy, layout_names(layout), float(fps), width, height, name, layout, (f"OpenPose JSON, {layout}",))


# ---------------------------------------------------------------- npz

def read_keypoints_npz(src, *, fps: float | None = None, width=None, height=None, limits: KeypointLimits | None = None,
                       name: str | None = None) -> Keypoints2D:  # fmt: skip
    limits = limits or KeypointLimits()
    name = name or (str(src) if not isinstance(src, (bytes, bytearray)) else "<bytes>.npz")
    data = bytes(src) if isinstance(src, (bytes, bytearray)) else _read_file(src, limits)
    if len(data) == 0:
        raise MotionError("empty", f"{name}: file is empty")
    if len(data) > limits.max_file_bytes:
        raise MotionError("limit_exceeded", f"{name}: {len(data)} bytes exceed {limits.max_file_bytes}")
    _check_npz_headers(data, name, limits)  # shapes and dtypes from the .npy headers, before any array is loaded
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:
        raise MotionError("parse_error", f"{name}: not a readable .npz ({exc})") from exc
    if not hasattr(z, "files") or "keypoints" not in z.files:
        raise MotionError("parse_error", f"{name}: an .npz with a 'keypoints' [F, J, 2] array is expected")
    try:
        return _keypoints_from_npz(z, name, fps, width, height, limits)
    except (ValueError, zipfile.BadZipFile, OSError, EOFError) as exc:
        raise MotionError("parse_error", f"{name}: corrupt .npz ({type(exc).__name__}: {exc})") from None


def _check_npz_headers(data: bytes, name: str, limits: KeypointLimits) -> None:
    """Every member's .npy header (no data read): plain numeric or string dtype (pickled object
    arrays are refused), at most max_array_values values; `keypoints` [F, J, 2|3] within the
    frame and joint limits."""
    from ..readers.arrays import read_npy_header

    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as exc:
        raise MotionError("parse_error", f"{name}: not a readable .npz ({exc})") from None
    if len(infos) > 64:
        raise MotionError("limit_exceeded", f"{name}: {len(infos)} arrays in a keypoint .npz (at most 64)")
    for info in infos:
        key = info.filename[:-4] if info.filename.endswith(".npy") else info.filename
        try:
            with zf.open(info) as f:
                shape, _, dtype = read_npy_header(f, f"{name}:{key}")
        except MotionError:
            raise
        except (zipfile.BadZipFile, zlib.error, OSError, EOFError, RuntimeError, NotImplementedError) as exc:
            raise MotionError("parse_error", f"{name}: corrupt member '{key}' ({exc})") from None
        if dtype.hasobject:
            raise MotionError("parse_error", f"{name}: array '{key}' holds pickled Python objects (dtype {dtype}); "
                                             "only numeric and string arrays are read")
        if dtype.fields is not None or dtype.kind not in "biufUS":
            raise MotionError("parse_error", f"{name}: array '{key}' has dtype {dtype}, not numbers or strings")
        values = int(np.prod(shape, dtype=object))
        if values > limits.max_array_values:
            raise MotionError("limit_exceeded", f"{name}: array '{key}' of shape {list(shape)} has {values} values, "
                                                f"over max_array_values {limits.max_array_values}")
        if info.file_size > limits.max_file_bytes:
            raise MotionError("limit_exceeded", f"{name}: array '{key}' is {info.file_size} bytes, over max_file_bytes {limits.max_file_bytes}")
        if key == "keypoints":
            if len(shape) != 3 or shape[2] not in (2, 3):
                raise MotionError("parse_error", f"{name}: keypoints must be [F, J, 2] (or 3 with confidence), got {tuple(shape)}")
            if shape[0] > limits.max_frames:
                raise MotionError("limit_exceeded", f"{name}: {shape[0]} frames exceed {limits.max_frames}")
            if shape[1] > limits.max_joints:
                raise MotionError("limit_exceeded", f"{name}: {shape[1]} joints exceed {limits.max_joints}")
            if dtype.kind not in "iuf":
                raise MotionError("parse_error", f"{name}: keypoints dtype {dtype} is not a number type")


def _keypoints_from_npz(z, name, fps, width, height, limits) -> Keypoints2D:
    k = np.asarray(z["keypoints"], dtype=np.float64)
    if k.ndim != 3 or k.shape[2] not in (2, 3):
        raise MotionError("parse_error", f"{name}: keypoints must be [F, J, 2] (or 3 with confidence), got {k.shape}")
    if k.shape[0] == 0 or k.shape[1] == 0:
        raise MotionError("empty", f"{name}: no frames or joints")
    if k.shape[0] > limits.max_frames:
        raise MotionError("limit_exceeded", f"{name}: {k.shape[0]} frames exceed {limits.max_frames}")
    xy = k[:, :, :2].copy()
    conf = k[:, :, 2] if k.shape[2] == 3 else (np.asarray(z["confidence"], np.float64) if "confidence" in z.files else None)
    if conf is not None:
        if conf.shape != xy.shape[:2]:
            raise MotionError("parse_error", f"{name}: confidence shape {conf.shape} != {xy.shape[:2]}")
        xy[conf <= 0] = np.nan
    if "joint_names" in z.files:
        names = tuple(str(s) for s in np.asarray(z["joint_names"]).reshape(-1))
        if len(names) != xy.shape[1]:
            raise MotionError("parse_error", f"{name}: {len(names)} joint_names for {xy.shape[1]} joints")
        layout = "names"
    else:
        layout = str(np.asarray(z["layout"]).reshape(-1)[0]) if "layout" in z.files else _BY_COUNT.get(xy.shape[1], "")
        if not layout:
            raise MotionError("parse_error", f"{name}: {xy.shape[1]} joints and no joint_names/layout to name them")
        names = layout_names(layout.lower())
        if len(names) != xy.shape[1]:
            raise MotionError("parse_error", f"{name}: layout {layout} has {len(names)} joints, keypoints {xy.shape[1]}")

    def scalar(key, default):
        if key in z.files:
            try:
                return float(np.asarray(z[key]).reshape(-1)[0])
            except (TypeError, ValueError) as exc:
                raise MotionError("parse_error", f"{name}: {key} is not a number") from exc
        return default

    f = fps if fps is not None else scalar("fps", 30.0)
    if not (np.isfinite(f) and 0 < f <= 1000):
        raise MotionError("parse_error", f"{name}: fps {f} out of range")
    return Keypoints2D(xy, names, f, width or scalar("width", None), height or scalar("height", None), name, layout)


def read_keypoints(src, **kw) -> Keypoints2D:
    """Dispatch: .npz -> read_keypoints_npz; a folder, .zip, .json or a list -> read_openpose."""
    if isinstance(src, (list, tuple)):
        return read_openpose(src, **kw)
    p = Path(src)
    if p.suffix.lower() == ".npz":
        return read_keypoints_npz(p, **kw)
    if p.is_dir() or p.suffix.lower() in (".zip", ".json"):
        if not p.exists():
            raise MotionError("io_error", f"{p}: no such file or folder")
        return read_openpose(p, **kw)
    raise MotionError("unsupported_format", f"{p}: not a keypoint file (.npz, OpenPose .json / folder / .zip)")


# ---------------------------------------------------------------- mapping to Human3.6M-16

def _index(names) -> dict[str, int]:
    idx = {}
    for i, n in enumerate(names):
        idx.setdefault(_norm(n), i)
    return idx


_ALIASES = {  # H36M joint -> name in the generic snake-case vocabulary (normalised)
    "RHip": "right_hip", "RKnee": "right_knee", "RFoot": "right_ankle",
    "LHip": "left_hip", "LKnee": "left_knee", "LFoot": "left_ankle",
    "LShoulder": "left_shoulder", "LElbow": "left_elbow", "LWrist": "left_wrist",
    "RShoulder": "right_shoulder", "RElbow": "right_elbow", "RWrist": "right_wrist",
}  # fmt: skip
HEAD_FACTOR = 1.5


def to_h36m16(kp: Keypoints2D) -> np.ndarray:
    """[F, 16, 2] in H36M16 order (NaN where a needed point is missing in a frame)."""
    xy = kp.xy
    idx = _index(kp.joint_names)
    if all(_norm(n) in idx for n in H36M16):  # already Human3.6M
        return xy[:, [idx[_norm(n)] for n in H36M16], :].copy()

    def get(name):
        i = idx.get(_norm(name))
        return None if i is None else xy[:, i, :]

    def mean(*pts):
        pts = [p for p in pts if p is not None]
        if len(pts) == 0:
            return None
        return np.mean(np.stack(pts), axis=0)

    out = np.full((xy.shape[0], 16, 2), np.nan)
    missing = []
    for j, n in enumerate(H36M16):
        if n in _ALIASES:
            p = get(_ALIASES[n])
            if p is None:
                missing.append(n)
            else:
                out[:, j] = p
    if missing:
        raise MotionError("parse_error", f"{kp.source}: keypoints lack {', '.join(missing)} (names {kp.joint_names[:6]}...)")
    lh, rh = get("left_hip"), get("right_hip")
    hip = mean(lh, rh)
    mid_hip = get("mid_hip")
    if mid_hip is not None:
        hip = np.where(np.isfinite(hip), hip, mid_hip)
    thorax = mean(get("left_shoulder"), get("right_shoulder"))
    neck = get("neck")
    if neck is not None:
        thorax = np.where(np.isfinite(thorax), thorax, neck)
    ears = mean(get("left_ear"), get("right_ear"))
    nose = get("nose")
    if ears is None and nose is None:
        raise MotionError("parse_error", f"{kp.source}: keypoints have neither nose nor ears (head)")
    if ears is None:
        face = nose
    elif nose is None:
        face = ears
    else:
        face = np.where(np.isfinite(ears), ears, nose)
    out[:, 0] = hip
    out[:, 8] = thorax
    out[:, 7] = 0.5 * (hip + thorax)
    out[:, 9] = thorax + HEAD_FACTOR * (face - thorax)
    return out
