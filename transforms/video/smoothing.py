"""Per-frame pose estimates -> a `Motion`: gaps, light temporal smoothing, axes (Beam-free).

Gaps: a frame without a confident person (None, or NaN) is a gap. Gaps up to `max_gap_s`
(0.5 s) are filled by linear interpolation per coordinate; leading/trailing gaps are trimmed;
a longer interior gap is also interpolated but only when the clip still has enough valid frames
(it is rare: tracking re-acquires on the next frame). The clip fails with
MotionError("no_motion") when fewer than `MIN_VALID_FRAMES` (8, the signature's minimum)
frames, or fewer than `min_valid_fraction` (50 %) of the sampled frames, have a person, or when
the valid frames span less than `min_valid_s` (MIN_VALID_S, 0.5 s) of a clip that is itself longer
than that. 0.5 s, not 1 s: a runner crossing the frame, a single punch or a jump is over in
0.5-1 s, and a user who films one wants it matched; under 0.5 s (15 frames at 30 fps) the
signature's smoothing leaves too little. The 50 % rule once rejected two of the four KTH jogging
clips (the runner found in 44-49 % of their frames): not because the runner was out of view, but
because the detection back-off (track.py) found them late; tracking back from the first
acquisition (VideoOptions.track_back_frames) finds them in 67-75 % of the frames, and the rule
is left as it is (the no-person early stop, estimator.py, is derived from it).
A short clip tracked throughout is kept: "too little left" is judged against what the clip has
(rendered HDM05 jumps last 0.7-0.9 s, and their MoCap originals have signatures).

Smoothing: a Gaussian over time (scipy.ndimage.gaussian_filter1d, mode "nearest") with
`sigma_frames` = 1.0 at the sampled rate by default: light on purpose, because the retrieval
signature smooths again (configs generic/canonical, sigma 6 frames at 30 fps) before it
differentiates; this pass only takes off BlazePose's frame-to-frame jitter. sigma 0 disables it.

Left/right flips (`fix_left_right_flips`, before gap filling and smoothing): BlazePose now and
then exchanges the labels of the body's left and right side for a few frames (back and side
views mostly). Walking through the valid frames in order, a frame whose left/right-swapped
landmarks are much closer to the previous valid (already corrected) frame than its own, i.e.
sum_j |x_t[m(j)] - x_prev[j]| < `lr_flip_ratio` * sum_j |x_t[j] - x_prev[j]| (m: the left/right
swap of the 33 names, Euclidean distances of world landmarks), is swapped back. A flip that
lasts the whole clip is not seen (nothing to compare with); the first valid frame sets the
labelling. Only names with a left_/right_ prefix are exchanged (BlazePose's 33; the lifter's
Human3.6M names, transforms/video/lift.py, are left as they are). lr_flip_ratio 0 disables it.

Axes of the output (world landmarks, `Motion.positions`): metres, origin at the hip centre of
each frame (BlazePose world landmarks are hip-centred, so global translation is NOT recovered),
x = image right, y = UP (MediaPipe's y-down negated), z = towards the camera (MediaPipe's z,
"away from the camera", negated too, so the frame stays right-handed: a 180-degree rotation
about x). `up_axis` "y". root None: there is no pelvis joint among the 33 points (the canonical
family "keypoints" derives the pelvis as the mean of the hips).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..motion import Motion, MotionError

__all__ = ["BLAZEPOSE_NAMES", "MIN_VALID_S", "fill_gaps", "smooth", "poses_to_motion", "MEDIAPIPE_TO_Y_UP", "left_right_permutation",
           "fix_left_right_flips", "LIMB_GROUPS", "limb_swap_frames", "fix_limb_swaps"]

BLAZEPOSE_NAMES = (
    "nose", "left_eye_inner", "left_eye", "left_eye_outer", "right_eye_inner", "right_eye",
    "right_eye_outer", "left_ear", "right_ear", "mouth_left", "mouth_right",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_pinky", "right_pinky", "left_index", "right_index", "left_thumb", "right_thumb",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
    "left_heel", "right_heel", "left_foot_index", "right_foot_index",
)  # fmt: skip

MEDIAPIPE_TO_Y_UP = np.diag([1.0, -1.0, -1.0]).astype(np.float32)


def fill_gaps(x: np.ndarray, valid: np.ndarray, max_gap: int) -> tuple[np.ndarray, np.ndarray, dict]:
    """x [F, ...]; valid [F] bool. Returns (x trimmed to the first..last valid frame with all
    interior gaps interpolated, the kept-frame slice mask, stats)."""
    valid = np.asarray(valid, bool)
    idx = np.flatnonzero(valid)
    if len(idx) == 0:
        return x[:0], valid, {"longest_gap": len(valid), "filled": 0}
    a, b = int(idx[0]), int(idx[-1]) + 1
    xs = np.array(x[a:b], dtype=np.float64)
    v = valid[a:b]
    longest, run = 0, 0
    for ok in v:
        run = 0 if ok else run + 1
        longest = max(longest, run)
    if not v.all():
        t = np.arange(len(v))
        flat = xs.reshape(len(v), -1)
        for c in range(flat.shape[1]):
            flat[~v, c] = np.interp(t[~v], t[v], flat[v, c])
        xs = flat.reshape(xs.shape)
    keep = np.zeros(len(valid), bool)
    keep[a:b] = True
    return xs, keep, {"longest_gap": longest, "filled": int((~v).sum()), "long_gaps": longest > max_gap}


def left_right_permutation(names) -> np.ndarray:
    """perm [J]: point j's mirror partner (left_* <-> right_*; others stay)."""
    names = tuple(names)
    pos = {n: i for i, n in enumerate(names)}
    out = np.arange(len(names))
    for i, n in enumerate(names):
        for a, b in (("left_", "right_"), ("right_", "left_")):
            if n.startswith(a) and (b + n[len(a):]) in pos:
                out[i] = pos[b + n[len(a):]]
    return out


LR_FLIP_RATIO = 0.5  # "much closer": the swapped frame costs under half of the unswapped one


def fix_left_right_flips(x: np.ndarray, valid: np.ndarray, names=BLAZEPOSE_NAMES,
                         ratio: float = LR_FLIP_RATIO) -> tuple[np.ndarray, int]:
    """x [F, J, 3], valid [F] -> (x with flipped frames swapped back, number of frames swapped).
    See the module docstring; invalid frames are skipped (neither changed nor compared)."""
    x = np.array(x, dtype=np.float64, copy=True)
    perm = left_right_permutation(names)
    if not ratio or ratio <= 0 or np.all(perm == np.arange(len(perm))):
        return x, 0
    swapped, prev = 0, None
    for t in np.flatnonzero(np.asarray(valid, bool)):
        if prev is not None:
            keep = float(np.linalg.norm(x[t] - prev, axis=-1).sum())
            flip = float(np.linalg.norm(x[t][perm] - prev, axis=-1).sum())
            if flip < ratio * keep:
                x[t] = x[t][perm]
                swapped += 1
        prev = x[t]
    return x, swapped


# BlazePose indices of each limb's points below the girdle (left side, right side): a side view
# often exchanges the near and far leg (or arm) alone, which the whole-body test above misses.
LIMB_GROUPS = {
    "legs": ((25, 27, 29, 31), (26, 28, 30, 32)),  # knee, ankle, heel, foot index
    "arms": ((13, 15, 17, 19, 21), (14, 16, 18, 20, 22)),  # elbow, wrist, pinky, index, thumb
}


def limb_swap_frames(image: np.ndarray, valid: np.ndarray, group) -> np.ndarray:
    """bool [F]: the valid frames whose left/right labels of one limb group (LIMB_GROUPS) are to
    be exchanged so that the group's image points, relative to the hip centre, move most smoothly:
    least summed acceleration |p[k] - 2 p[k-1] + p[k-2]| over consecutive valid frames (a Viterbi
    over the labelling of two frames; acceleration, not displacement, because two legs passing
    each other in a side view move as little when they "bounce" as when they cross). Of the two
    labellings that move alike (all exchanged or none), the one closer to the model's own is kept."""
    left, right = list(group[0]), list(group[1])
    idx = np.flatnonzero(np.asarray(valid, bool))
    out = np.zeros(len(valid), bool)
    if len(idx) < 3:
        return out
    xy = np.asarray(image, np.float64)[idx, :, :2]
    rel = xy - 0.5 * (xy[:, 23:24] + xy[:, 24:25])
    lab = np.stack([np.concatenate([rel[:, left], rel[:, right]], 1), np.concatenate([rel[:, right], rel[:, left]], 1)])
    s = np.array([0, 1])
    # cost[a, b]: the best path with labelling a at frame k-1 and b at frame k
    cost = np.linalg.norm(lab[s[None, :], 1] - lab[s[:, None], 0], axis=-1).sum(axis=-1)
    back = np.zeros((len(idx), 2, 2), np.int8)
    for k in range(2, len(idx)):
        # acc[a, b, c]: labellings a, b, c at frames k-2, k-1, k
        acc = np.linalg.norm(lab[s[None, None, :], k] - 2 * lab[s[None, :, None], k - 1] + lab[s[:, None, None], k - 2],
                             axis=-1).sum(axis=-1)
        total = cost[:, :, None] + acc
        back[k] = np.argmin(total, axis=0)
        cost = total.min(axis=0)
    b, c = np.unravel_index(int(np.argmin(cost)), cost.shape)
    states = np.zeros(len(idx), bool)
    states[-1], states[-2] = bool(c), bool(b)
    for k in range(len(idx) - 1, 1, -1):
        states[k - 2] = bool(back[k, int(states[k - 1]), int(states[k])])
    if states.mean() > 0.5:  # exchanging every frame's labels moves the same: keep the model's majority
        states = ~states
    out[idx] = states
    return out


def fix_limb_swaps(image: np.ndarray, world: np.ndarray, valid: np.ndarray, groups=("legs", "arms")):
    """(image, world, frames exchanged per group): copies with each group's left/right points
    exchanged where `limb_swap_frames` says (image [F, 33, >=2], world [F, 33, 3])."""
    image, world = np.array(image, copy=True), np.array(world, copy=True)
    counts = {}
    for g in groups:
        left, right = LIMB_GROUPS[g]
        sw = limb_swap_frames(image, valid, LIMB_GROUPS[g])
        for a in (image, world):
            part = a[sw]
            part[:, list(left) + list(right)] = part[:, list(right) + list(left)]
            a[sw] = part
        counts[g] = int(sw.sum())
    return image, world, counts

def smooth(x: np.ndarray, sigma_frames: float) -> np.ndarray:
    if sigma_frames and sigma_frames > 0 and len(x) > 1:
        return gaussian_filter1d(np.asarray(x, np.float64), float(sigma_frames), axis=0, mode="nearest")
    return np.asarray(x, np.float64)


MIN_VALID_FRAMES = 8  # = signature.MIN_FRAMES: fewer frames give no usable second derivatives
MIN_VALID_S = 0.5  # see the module docstring


def poses_to_motion(
    world: np.ndarray,
    valid: np.ndarray,
    fps: float,
    *,
    source: str = "",
    sigma_frames: float = 1.0,
    max_gap_s: float = 0.5,
    min_valid_s: float = MIN_VALID_S,
    min_valid_fraction: float = 0.5,
    joint_names=BLAZEPOSE_NAMES,
    fmt: str = "video",
    notes=(),
    to_y_up: np.ndarray | None = MEDIAPIPE_TO_Y_UP,
    root: int | None = None,
    parents=None,
    lr_flip_ratio: float = LR_FLIP_RATIO,
) -> Motion:
    """world [F, J, 3] (NaN or anything where not valid), valid [F] -> Motion.
    lr_flip_ratio: `fix_left_right_flips` threshold (0: off)."""
    world = np.asarray(world, np.float64)
    valid = np.asarray(valid, bool) & np.isfinite(world).all(axis=(1, 2))
    n, nv = len(valid), int(valid.sum())
    if n == 0:
        raise MotionError("empty", f"{source}: no frames")
    need_s = min(min_valid_s, n / fps)
    if nv < MIN_VALID_FRAMES or nv < min_valid_fraction * n or nv / fps < need_s - 1e-9:
        raise MotionError(
            "no_motion",
            f"{source}: a person was found in {nv} of {n} frames ({nv / fps:.2f} s); need >= {MIN_VALID_FRAMES} frames, "
            f">= {min_valid_fraction:.0%} of the frames and >= {need_s:.2f} s",
        )
    max_gap = int(round(max_gap_s * fps))
    notes = list(notes)
    if lr_flip_ratio and lr_flip_ratio > 0:
        world, n_swapped = fix_left_right_flips(world, valid, joint_names, lr_flip_ratio)
        if n_swapped:
            notes.append(f"{n_swapped} frames with left/right swapped landmarks swapped back")
    xs, _, stats = fill_gaps(world, valid, max_gap)
    if stats["filled"]:
        notes.append(f"{stats['filled']} frames without a person interpolated (longest gap {stats['longest_gap']} frames)")
    if stats.get("long_gaps"):
        notes.append(f"warning: a gap longer than {max_gap_s:g} s was interpolated")
    if len(xs) < n:
        notes.append(f"{n - len(xs)} leading/trailing frames without a person trimmed")
    xs = smooth(xs, sigma_frames)
    if sigma_frames:
        notes.append(f"Gaussian smoothing over time, sigma {sigma_frames:g} frames")
    if to_y_up is not None:
        xs = xs @ np.asarray(to_y_up, np.float64).T
    return Motion(
        positions=xs.astype(np.float32), fps=float(fps), joint_names=tuple(joint_names), root=root, parents=parents,
        source=source, format=fmt, up_axis="y", unit_scale=1.0, notes=tuple(notes),
    )  # fmt: skip
