"""What the video path reconstructs from the real labelled videos (issue 11, item 1): a diagnosis.

For each scored query of bench/real_video_quality.py (or the classes given with --classes) it
prints, from the BlazePose outputs (cached as in the quality bench, so nothing is re-run):

- frames, sampled fps, the valid-frame fraction, the longest run of valid frames (s), and
  whether the shipped `min_valid_s` (and a candidate value, --min-valid-s) rejects the clip;
- person switches: jumps of the image hip centre between consecutive valid frames larger than
  0.25 x the person's image height (a tracker that moved to someone else, or a re-detection);
- left/right flips: frames `fix_left_right_flips` swaps back;
- jitter: the median frame-to-frame second difference of the wrists, in metres (world landmarks)
  and in body heights (image landmarks): noise the signature's smoothing has to absorb;
- what moves: the range (5-95 %) of the two wrists relative to the hip centre, per world axis
  (x image-right, y up, z towards the camera) and in the image plane (x, y over body height), and
  the fraction of the wrists' motion energy along the camera axis (z) in the world landmarks:
  a punch seen from the front moves mostly along z, which monocular BlazePose estimates least;
- facing: the median angle of the shoulder line to the image plane (0 = facing the camera).

With ``--ranks`` (builds the whole shared index of bench/real_video_quality.py, ~1-2 min) it
adds, per query and for the default configuration and the learned metric with the noise term
(what `query` uses on an index built with labels): the rank of the first clip of the query's
class and the best rank of the nearest classes; and for the default configuration, the three
signature statistics (canonical pairs, weighted L1 terms of transforms/distance.py) that most
separate the best clip of the right class from the best clip of another class, with the
query's median value beside both clips' (why the right class is not in the top 5).

With ``--kinematics`` it prints what reaches the signature of the limbs' motion, per query and
for the index clips of the same classes (median per class and source; ``--kin-classes`` adds
classes, e.g. run): on the canonical points of the default signature (30 fps, root-centred),
without and with the signature's own smoothing (canonical: Gaussian, sigma 6 frames at 30 fps):
the std of the elbow and knee angles (degrees), the median wrist speed relative to the pelvis
(m/s), the dominant frequency of the elbow / knee angle (Hz, unsmoothed) and the share of that
frequency's amplitude the smoothing keeps (exp(-2 pi^2 sigma^2 f^2)), and the body size (sum of
the limb segments, m; the signature's speeds are in m/s, so a wrongly sized skeleton would scale
them). Motion faster than ~1.5 Hz barely reaches the signature of any clip, video or MoCap.

With ``--signature-sigma 6,3,1.5`` (a counterfactual, ~1-2 min per value) the default
configuration ranks the queries against the whole index with the canonical signature's smoothing
set to each sigma (frames at 30 fps) for the index's clips and the queries alike (6 is the shipped
signature, so its row repeats the quality bench's default column): hit@5 per half and per
class, and the first rank of the right class for punch and jog. It asks whether the signature's
smoothing, not the video path, is what hides the jabs and the strides; the stored signatures and
the shipped configuration are left as they are.

It changes no parameter; it is a diagnosis of the development videos (both halves are printed,
choices are made on half A).

    python bench/real_video_diagnosis.py [--cache DIR] [--classes punch,clap,jog] [--min-valid-s 0.5] [--ranks]
        [--kinematics [--kin-classes run]] [--signature-sigma 6,3,1.5]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import cache_dir, cached_video_poses, default_shared  # noqa: E402

# BlazePose indices
L_SH, R_SH, L_WR, R_WR, L_HIP, R_HIP, NOSE, L_ANK, R_ANK = 11, 12, 15, 16, 23, 24, 0, 27, 28


def longest_run(valid: np.ndarray) -> int:
    best = cur = 0
    for v in valid:
        cur = cur + 1 if v else 0
        best = max(best, cur)
    return best


def diagnose(vp, opts) -> dict:
    from mocap_retrieval.transforms.video.smoothing import fix_left_right_flips

    v = np.asarray(vp.valid, bool)
    n, nv = len(v), int(v.sum())
    out = dict(frames=n, fps=vp.fps, valid=nv / max(n, 1), run_s=longest_run(v) / vp.fps, valid_s=nv / vp.fps)
    if nv < 3:
        return out
    img = vp.image[v, :, :2].astype(np.float64)
    wld = vp.world[v].astype(np.float64) * np.array([1.0, -1.0, -1.0])  # y up, z towards the camera
    hip_img = 0.5 * (img[:, L_HIP] + img[:, R_HIP])
    height = np.median(np.linalg.norm(img[:, NOSE] - 0.5 * (img[:, L_ANK] + img[:, R_ANK]), axis=1))
    height = max(height, 1e-6)
    jumps = np.linalg.norm(np.diff(hip_img, axis=0), axis=1) / height
    out["switches"] = int((jumps > 0.25).sum())
    _, out["lr_flips"] = fix_left_right_flips(vp.world, v, ratio=opts.lr_flip_ratio)
    wr_w = wld[:, [L_WR, R_WR]]
    wr_i = (img[:, [L_WR, R_WR]] - hip_img[:, None]) / height
    if len(wr_w) >= 3:
        out["jitter_w_mm"] = 1000 * float(np.median(np.linalg.norm(np.diff(wr_w, 2, axis=0), axis=-1)))
        out["jitter_i_pct"] = 100 * float(np.median(np.linalg.norm(np.diff(wr_i, 2, axis=0), axis=-1)))
    rng = lambda a: float(np.percentile(a, 95) - np.percentile(a, 5))  # noqa: E731
    out["wrist_w"] = [rng(wr_w[..., k]) for k in range(3)]
    out["wrist_i"] = [rng(wr_i[..., k]) for k in range(2)]
    vel = np.diff(wr_w, axis=0)
    e = (vel ** 2).sum(axis=(0, 1))
    out["z_share"] = float(e[2] / max(e.sum(), 1e-12))
    sh = wld[:, R_SH] - wld[:, L_SH]
    out["facing_deg"] = float(np.degrees(np.median(np.abs(np.arctan2(sh[:, 2], np.abs(sh[:, 0]) + 1e-9)))))
    return out


STAT_NAMES = ["s"] + [f"{c}.{st}" for c in ("v1", "a1", "d", "v2", "a2", "v3", "a3") for st in ("mean", "sd", "skew")]


def ranks(queries, est, cache, shared) -> None:
    """The --ranks table (see the module docstring)."""
    import real_video_quality
    from real_video_quality import SIG_CONFIGS, WholeIndex, video_signatures

    from mocap_retrieval.transforms.degrade import NoiseOptions
    from mocap_retrieval.transforms.distance import _split_weights
    from mocap_retrieval.transforms.metric import DEFAULT_NOISE, VIDEO_FUSION_WEIGHT

    real_video_quality.FUSE[0] = VIDEO_FUSION_WEIGHT  # the query job's small-person video rule, as the quality bench
    from mocap_retrieval.transforms.retrieval import resolve_config

    index = WholeIndex(shared, cache, noise={"learned+noise": DEFAULT_NOISE or NoiseOptions()})
    packed, members = index.index.packed["canonical"], index.index.members["canonical"]
    _, _, active, mult, _ = _split_weights(resolve_config("default").weights, index.index.scales["canonical"], False)
    x = packed.features.reshape(packed.n, -1, packed.features.shape[1]).astype(np.float64)[:, :, active]
    labels = index.labels[members]
    print(f"\nRanks against the whole index ({index.index.n} clips; {len(SIG_CONFIGS)} signature configurations)")
    print("| h | video | class | config | first right | nearest classes (best rank) | default: statistics that separate "
          "the best right clip from the best other (query / right / other, median over pairs) |")
    print("|---|---|---|---|---|---|---|")
    for q in queries:
        sig = video_signatures(est, q["path"], cache)[0]
        if sig is None:
            print(f"| {q['half']} | {Path(q['name']).stem[:40]} | {q['label']} | - | rejected | | |")
            continue
        for config in ("default", "learned+noise"):
            d = index.distances(sig, config)
            order = np.lexsort((np.arange(d.size), np.where(np.isfinite(d), d, np.inf)))
            best: dict = {}
            for r, i in enumerate(order):
                best.setdefault(index.labels[i], r)
            near = " ".join(f"{c}:{best[c]}" for c in sorted(best, key=best.get)[:4])
            why = ""
            if config == "default" and "canonical" in sig:
                qf = np.asarray(sig["canonical"].features, np.float64)[:, active]
                terms = np.abs(x - qf[None]) * mult  # [clips, pairs, statistics]
                tot = terms.sum(axis=(1, 2))
                own = labels == q["label"]
                g = np.flatnonzero(own)[np.argmin(tot[own])]
                o = np.flatnonzero(~own)[np.argmin(tot[~own])]
                gap = terms[g].sum(axis=0) - terms[o].sum(axis=0)
                why = "; ".join(f"{STAT_NAMES[active[k]]} {np.median(qf[:, k] / mult[k]):.3g} / "
                                f"{np.median(x[g, :, k] / mult[k]):.3g} / {np.median(x[o, :, k] / mult[k]):.3g}"
                                for k in np.argsort(-gap)[:3])
            print(f"| {q['half']} | {Path(q['name']).stem[:40]} | {q['label']} | {config} | {best.get(q['label'], '-')} "
                  f"| {near} | {why} |", flush=True)


def _angle(x, a, b, c):
    u, w = x[:, a] - x[:, b], x[:, c] - x[:, b]
    cos = (u * w).sum(axis=1) / np.maximum(np.linalg.norm(u, axis=1) * np.linalg.norm(w, axis=1), 1e-12)
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def _dominant_hz(y, fps) -> float:
    """The strongest frequency in 0.25-8 Hz of a detrended, Hann-windowed curve (zero-padded FFT)."""
    y = y - y.mean()
    n = max(512, len(y))
    f = np.fft.rfftfreq(n, 1.0 / fps)
    a = np.abs(np.fft.rfft(y * np.hanning(len(y)), n))
    band = (f >= 0.25) & (f <= 8.0)
    return float(f[band][np.argmax(a[band])]) if band.any() else float("nan")


# canonical points (canonical.CANONICAL_POINTS): (shoulder, elbow, wrist) and (hip, knee, ankle) per side
_ARMS, _LEGS = ((4, 5, 6), (7, 8, 9)), ((10, 11, 12), (13, 14, 15))
KIN_KEYS = ("elbow_sd", "elbow_sd_sig", "elbow_hz", "elbow_gain", "wrist_v", "wrist_v_sig", "knee_sd", "knee_sd_sig",
            "knee_hz", "knee_gain", "size_m")


def limb_kinematics(m) -> dict | None:
    """The --kinematics numbers of one Motion (None when its names give no canonical points)."""
    from dataclasses import replace

    from mocap_retrieval.schemas.signatures import SIGNATURE_CONFIGS
    from mocap_retrieval.transforms.canonical import canonical_points
    from mocap_retrieval.transforms.signature import _fill_nan, body_size, prepare_positions

    cfg = SIGNATURE_CONFIGS["canonical"]
    p = canonical_points(m.joint_names, _fill_nan(m.positions))
    if p is None:
        return None
    raw, fps = prepare_positions(p, m.fps, replace(cfg, smooth_sigma_frames=0.0), root=0, canonical=True)
    sig, _ = prepare_positions(p, m.fps, cfg, root=0, canonical=True)
    sigma_s = cfg.smooth_sigma_frames / fps
    out = {"size_m": body_size(raw, "limbs")}
    for name, chains in (("elbow", _ARMS), ("knee", _LEGS)):
        curves = [(_angle(raw, *c), _angle(sig, *c)) for c in chains]
        k = int(np.argmax([np.std(r) for r, _ in curves]))  # the limb that moves most
        out[f"{name}_sd"], out[f"{name}_sd_sig"] = float(np.std(curves[k][0])), float(np.std(curves[k][1]))
        hz = _dominant_hz(curves[k][0], fps)
        out[f"{name}_hz"] = hz
        out[f"{name}_gain"] = float(np.exp(-2.0 * np.pi ** 2 * sigma_s ** 2 * hz ** 2))
    for key, x in (("wrist_v", raw), ("wrist_v_sig", sig)):
        v = np.gradient(x, 1.0 / fps, axis=0)
        out[key] = max(float(np.median(np.linalg.norm(v[:, j], axis=1))) for j in (6, 9))
    return out


def kinematics(queries, est, cache, shared, extra_classes) -> None:
    """The --kinematics table (see the module docstring)."""
    from collections import defaultdict

    from _clips import cached_motion, read_manifest

    from mocap_retrieval.transforms.motion import MotionError

    print("\nLimb motion that reaches the signature (canonical points, 30 fps; '_sig': after the signature's "
          "smoothing; degrees, m/s, Hz; gain: the share of the dominant frequency's amplitude the smoothing keeps)")
    print("| h | clip | class | " + " | ".join(KIN_KEYS) + " |")
    print("|---|---|---|" + "---|" * len(KIN_KEYS))
    fmt = lambda k: " | ".join(f"{k[key]:.2f}" for key in KIN_KEYS)  # noqa: E731
    for q in queries:
        vp, _ = cached_video_poses(est, q["path"], cache)
        try:
            k = limb_kinematics(est.motion_from_poses(vp))
        except MotionError:
            k = None
        print(f"| {q['half']} | {Path(q['name']).stem[:40]} | {q['label']} | " + (fmt(k) if k else "rejected") + " |")
    classes = {q["label"] for q in queries} | set(extra_classes)
    groups = defaultdict(list)
    for r in read_manifest(shared):
        if r["label"] in classes:
            try:
                k = limb_kinematics(cached_motion(shared, r["path"], cache))
            except (MotionError, OSError, ValueError):
                continue
            if k:
                groups[(r["label"], r["source"])].append(k)
    for (lab, src), ks in sorted(groups.items()):
        med = {key: float(np.median([k[key] for k in ks])) for key in KIN_KEYS}
        print(f"| index | {src}, median of {len(ks)} | {lab} | " + fmt(med) + " |")


def smoothing_counterfactual(queries, est, cache, shared, sigmas) -> None:
    """The --signature-sigma table (see the module docstring)."""
    from collections import defaultdict
    from dataclasses import replace

    from _clips import cached_signatures, read_manifest

    from mocap_retrieval.schemas.signatures import SIGNATURE_CONFIGS
    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.normalization import fit_normalization
    from mocap_retrieval.transforms.retrieval import RetrievalIndex, clip_distances
    from mocap_retrieval.transforms.signature import Signature, compute_signature

    rows = read_manifest(shared)
    labels = np.array([r["label"] for r in rows], dtype=object)
    generic = cached_signatures(shared, rows, cache, "generic")
    motions = {}
    for q in queries:
        vp, _ = cached_video_poses(est, q["path"], cache)
        try:
            motions[q["name"]] = est.motion_from_poses(vp)
        except MotionError:
            motions[q["name"]] = None
    print("\nDefault configuration with the canonical signature smoothed by sigma frames at 30 fps (index and "
          "queries alike; 6 = shipped): hit@5 | first rank of the right class (punch, jog)")
    print("| sigma | half A | half B | all | per class (all) | punch first ranks | jog first ranks |")
    print("|---|---|---|---|---|---|---|")
    for sigma in sigmas:
        cfg = replace(SIGNATURE_CONFIGS["canonical"], smooth_sigma_frames=float(sigma))
        canon = cached_signatures(shared, rows, cache, cfg)
        sigs = [{c: v for c, v in (("canonical", canon[i]), ("generic", generic[i])) if isinstance(v, Signature)}
                for i in range(len(rows))]
        index = RetrievalIndex.from_signatures(sigs)
        index = RetrievalIndex(index.n, index.packed, index.members, fit_normalization(index, ("default",)))
        res = []
        for q in queries:
            m = motions[q["name"]]
            if m is None:
                res.append((q, False, None))
                continue
            d = clip_distances({"canonical": compute_signature(m, cfg)}, index, "default")
            order = np.lexsort((np.arange(d.size), np.where(np.isfinite(d), d, np.inf)))
            rel = labels[order] == q["label"]
            res.append((q, bool(rel[:5].any()), int(np.argmax(rel)) if rel.any() else None))
        cell = lambda sel: f"{sum(h for q, h, _ in sel)}/{len(sel)}"  # noqa: E731
        per = defaultdict(list)
        for r in res:
            per[r[0]["label"]].append(r)
        print(f"| {sigma:g} | {cell([r for r in res if r[0]['half'] == 'A'])} | {cell([r for r in res if r[0]['half'] == 'B'])} "
              f"| {cell(res)} | " + " ".join(f"{lab} {cell(rs)}" for lab, rs in sorted(per.items())) + " | "
              + " ".join(str(r[2]) for r in per.get("punch", [])) + " | " + " ".join(str(r[2]) for r in per.get("jog", []))
              + " |", flush=True)


def main(argv=None) -> int:
    from real_video_quality import real_queries

    from mocap_retrieval.transforms.motion import MotionError
    from mocap_retrieval.transforms.video import VideoOptions, VideoPoseEstimator

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--shared", default=str(default_shared()))
    ap.add_argument("--cache", default=None)
    ap.add_argument("--classes", default="", help="only these query classes (default all scored ones)")
    ap.add_argument("--min-valid-s", type=float, default=0.5, help="the candidate minimum to compare with")
    ap.add_argument("--ranks", action="store_true", help="also the ranks against the whole shared index (slow)")
    ap.add_argument("--kinematics", action="store_true",
                    help="also the limb motion that reaches the signature, queries beside the index's clips")
    ap.add_argument("--kin-classes", default="run", help="index classes added to the --kinematics table")
    ap.add_argument("--signature-sigma", default="",
                    help="comma-separated canonical-signature smoothing sigmas (frames at 30 fps) for the "
                         "counterfactual ranking table, e.g. 6,3,1.5 (6: the shipped signature)")
    args = ap.parse_args(argv)
    shared, cache = Path(args.shared), cache_dir(args.cache)
    index_classes = {"punch", "clap", "wave", "walk", "jog", "jump", "squat", "dance"}
    queries, _ = real_queries(shared, index_classes)
    if args.classes:
        keep = set(args.classes.split(","))
        queries = [q for q in queries if q["label"] in keep]
    est = VideoPoseEstimator()
    shipped = est.options.min_valid_s
    cand = VideoPoseEstimator(model=est.model, options=VideoOptions(min_valid_s=args.min_valid_s))
    print(f"{len(queries)} videos; shipped min_valid_s {shipped:g}, candidate {args.min_valid_s:g}\n")
    print("| h | video | class | frames@fps | valid | run s | switch | L/R | jit mm | jit %h | wrist world x/y/z m "
          "| wrist img x/y h | z share | facing | shipped | candidate |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for q in queries:
        vp, _ = cached_video_poses(est, q["path"], cache)
        d = diagnose(vp, est.options)
        verdict = []
        for e in (est, cand):
            try:
                e.motion_from_poses(vp)
                verdict.append("ok")
            except MotionError as exc:
                verdict.append(exc.kind)
        w = d.get("wrist_w", [np.nan] * 3)
        i = d.get("wrist_i", [np.nan] * 2)
        print(f"| {q['half']} | {Path(q['name']).stem[:40]} | {q['label']} | {d['frames']}@{d['fps']:g} | {d['valid']:.2f} "
              f"| {d['run_s']:.2f} | {d.get('switches', '-')} | {d.get('lr_flips', '-')} | {d.get('jitter_w_mm', np.nan):.0f} "
              f"| {d.get('jitter_i_pct', np.nan):.1f} | {w[0]:.2f}/{w[1]:.2f}/{w[2]:.2f} | {i[0]:.2f}/{i[1]:.2f} "
              f"| {d.get('z_share', np.nan):.2f} | {d.get('facing_deg', np.nan):.0f} | {verdict[0]} | {verdict[1]} |")
    if args.kinematics:
        kinematics(queries, est, cache, shared, [c for c in args.kin_classes.split(",") if c])
    if args.signature_sigma:
        smoothing_counterfactual(queries, est, cache, shared, [float(x) for x in args.signature_sigma.split(",")])
    if args.ranks:
        ranks(queries, est, cache, shared)
    return 0


if __name__ == "__main__":
    sys.exit(main())
