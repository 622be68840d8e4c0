"""Retrieval configurations, the index they apply to, and ranking (Beam-free, numpy only).

- Weights: `PAPER_WEIGHTS` (README, The method 5: all 1) and `DEFAULT_WEIGHTS` (FINDINGS.md's
  coordinate search, to be re-fitted by `fit-weights`, transforms/weights.py).
- `RetrievalConfig`: how a query is scored (which signature configuration, weights, window,
  histogram, registration, mirror, and a fallback signature configuration with its calibration);
  the named ones are `RETRIEVAL_CONFIGS` ("paper", "default"), `resolve_config` looks them up.
- `RetrievalIndex`: the stored clips packed once per signature configuration, with the
  per-feature scales and calibration factors of a normalization (transforms/normalization.py).
- `scoring_groups`: the one rule that splits the clips into those scored with the primary
  signature and those scored with the fallback one; exact ranking (`clip_distances`, `rank`) and
  the coarse shortlist (transforms/shortlist.py) both use it, so they always agree.

The distance D(S, S') itself is transforms/distance.py.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Mapping, Sequence

import numpy as np

from ..schemas.signatures import config_names
from .distance import (
    PackedSignatures,
    check_precision,
    check_scale,
    check_weights,
    distances,
    feature_scale,
    ranking_order,
)
from .signature import FEATURE_NAMES, N_FEATURES, Signature

__all__ = [
    "PAPER_WEIGHTS",
    "DEFAULT_WEIGHTS",
    "RetrievalConfig",
    "RETRIEVAL_CONFIGS",
    "resolve_config",
    "RetrievalIndex",
    "ScoringGroup",
    "scoring_groups",
    "query_signature_pair",
    "clip_distances",
    "rank",
    "pack_rows",
    "jsonable",
]

# --------------------------------------------------------------------------------------------
# Weights. Index 0 weights the histogram term D_H, 1..21 the kinematic statistics (FEATURE_NAMES).

PAPER_WEIGHTS = (1.0,) * N_FEATURES


def _weights_by_name(values: Mapping[str, float]) -> tuple[float, ...]:
    w = np.zeros(N_FEATURES)
    for name, v in values.items():
        w[FEATURE_NAMES.index(name)] = v
    return tuple(float(x) for x in w)


# Starting point for the default configuration: the coordinate-search result of FINDINGS.md
# ("best combination", step 6; fitted on HDM05 bd, bk, dg, canonical layout, CV(d) in the d_mean
# slot, std scale, no histogram). They are the research prototype's numbers, not ours: they must
# be re-fitted with our own `fit-weights` job (transforms/weights.py) on training data only, and
# the fitted values replace these through RetrievalConfig.with_weights / the weights JSON.
DEFAULT_WEIGHTS = _weights_by_name(
    {
        "s": 0.0,
        "v1_mean": 0.0, "v1_std": 0.25, "v1_skew": 0.0,
        "a1_mean": 1.0, "a1_std": 0.5, "a1_skew": 0.5,
        "d_mean": 4.0, "d_std": 4.0, "d_skew": 4.0,  # d_mean holds CV(d) = std(d)/mean(d) here
        "v2_mean": 0.0, "v2_std": 0.5, "v2_skew": 0.0,
        "a2_mean": 2.0, "a2_std": 2.0, "a2_skew": 0.5,
        "v3_mean": 0.25, "v3_std": 1.0, "v3_skew": 2.0,
        "a3_mean": 0.0, "a3_std": 0.0, "a3_skew": 1.0,
    }
)


# --------------------------------------------------------------------------------------------
# Named retrieval configurations


@dataclass(frozen=True)
class RetrievalConfig:
    """How a query is scored against the index.

    signature: the signature configuration compared (a column group of the signature table);
    weights: 22 values (index 0 weights D_H); window: registration half-width w; histogram: use
    D_H; registration: False only for the canonical layout (c(i) = i); mirror: canonical layout
    only, D = min(D(q, k), D(mirror(q), k)) (transforms/distance.py; no effect on the registered
    fallback, which has no point names).
    fallback: where the query or a clip lacks the primary signature, compare this signature
    configuration instead (with the fallback_* settings) and multiply its distance by the
    calibration factor stored in the normalization (key calibration[<config name>]), so both
    kinds of distance share one ranking. None: such clips get distance +inf (ranked last).
    """

    name: str
    signature: str
    weights: tuple[float, ...]
    window: int = 7
    histogram: bool = True
    registration: bool = True
    fallback: str | None = None
    fallback_weights: tuple[float, ...] | None = None
    fallback_window: int = 7
    fallback_histogram: bool = False
    fallback_registration: bool = True
    precision: str = "float64"  # per-row cost arithmetic, see distances()
    # Off in "default": on the development data it lowered P1 (HDM05 leave-one-actor-out) macro
    # MAP 0.944 -> 0.931 and P2 0.626 -> 0.625 (bench/retrieval_quality.py --mirror): each
    # HDM05 class there has one handedness only (kick = kickLFront, grabHighR, ...) and UTD keeps
    # swipe_left / swipe_right apart. Note: the coarse shortlist (coarse.py) bounds the unmirrored
    # distance only, so a mirrored configuration needs exact search or a mirrored coarse stage.
    mirror: bool = False
    notes: str = ""

    def __post_init__(self):
        check_precision(self.precision)
        check_weights(self.weights)
        if self.fallback_weights is not None:
            check_weights(self.fallback_weights)

    def with_weights(self, weights, fallback_weights=None) -> "RetrievalConfig":
        fw = self.fallback_weights if fallback_weights is None else tuple(float(x) for x in fallback_weights)
        return replace(self, weights=tuple(float(x) for x in check_weights(weights)), fallback_weights=fw)

    def primary_kwargs(self) -> dict:
        return dict(weights=self.weights, window=self.window, histogram=self.histogram,
                    registration=self.registration, precision=self.precision,
                    mirror=self.mirror and not self.registration)

    def fallback_kwargs(self) -> dict:
        return dict(weights=self.fallback_weights if self.fallback_weights is not None else self.weights,
                    window=self.fallback_window, histogram=self.fallback_histogram,
                    registration=self.fallback_registration, precision=self.precision)

    def to_dict(self) -> dict:
        return jsonable(self.__dict__)


RETRIEVAL_CONFIGS: dict[str, RetrievalConfig] = {
    "paper": RetrievalConfig(
        "paper", signature="paper", weights=PAPER_WEIGHTS, window=7, histogram=True, registration=True,
        notes="README, The method 3 as written: D_H + 21 features, registration w = 7, all weights 1, std scale",
    ),
    "default": RetrievalConfig(
        "default", signature="canonical", weights=DEFAULT_WEIGHTS, window=0, histogram=False, registration=False,
        fallback="generic", fallback_weights=DEFAULT_WEIGHTS, fallback_window=7, fallback_histogram=False,
        notes="canonical pairs (no registration, no histogram, CV(d)); generic signature with registration "
              "w = 7, calibrated onto the canonical scale, where a side has no canonical signature",
    ),
}


def resolve_config(config: str | RetrievalConfig) -> RetrievalConfig:
    if isinstance(config, RetrievalConfig):
        return config
    try:
        return RETRIEVAL_CONFIGS[config]
    except KeyError:
        raise ValueError(f"unknown retrieval config {config!r}; known: {sorted(RETRIEVAL_CONFIGS)}") from None


class RetrievalIndex:
    """The stored clips, packed once per signature configuration.

    packed[c]: PackedSignatures of the clips that have configuration c; members[c]: their
    positions (0..n-1, the order of the rows given). scales[c]: sigma of c (from the
    normalization if given, else computed from these clips)."""

    def __init__(self, n: int, packed: dict, members: dict, normalization: dict | None = None,
                 clip_ids: Sequence[str] | None = None):
        self.n = int(n)
        self.packed = packed
        self.members = members
        self.normalization = dict(normalization or {})
        self.clip_ids = list(clip_ids) if clip_ids is not None else None
        self._has = {c: np.isin(np.arange(self.n), m) for c, m in members.items()}
        self._subsets: dict = {}
        scales = dict(self.normalization.get("scale", {}))
        self.scales = {}
        for c, p in packed.items():
            self.scales[c] = check_scale(scales[c]) if c in scales else feature_scale(p)

    @classmethod
    def from_rows(cls, rows: Sequence[Mapping], configs: Sequence[str] | None = None,
                  normalization: dict | None = None) -> "RetrievalIndex":
        """Signature-table row dicts -> index (configs: those packed, None = every registered one)."""
        packed, members = {}, {}
        for c in config_names() if configs is None else configs:
            p, kept = pack_rows(rows, c)
            if p is not None:
                packed[c], members[c] = p, kept
        return cls(len(rows), packed, members, normalization, [r.get("clip_id") for r in rows])

    @classmethod
    def from_signatures(cls, signatures: Sequence[Mapping[str, Signature | None]],
                        normalization: dict | None = None, clip_ids=None) -> "RetrievalIndex":
        """signatures: one {config: Signature or None} per clip."""
        configs = sorted({c for d in signatures for c, s in d.items() if isinstance(s, Signature)})
        packed, members = {}, {}
        for c in configs:
            kept = [i for i, d in enumerate(signatures) if isinstance(d.get(c), Signature)]
            packed[c] = PackedSignatures.from_signatures([signatures[i][c] for i in kept])
            members[c] = np.asarray(kept, dtype=np.int64)
        return cls(len(signatures), packed, members, normalization, clip_ids)

    def has(self, config: str) -> np.ndarray:
        return self._has.get(config, np.zeros(self.n, dtype=bool))

    def restricted(self, config: str, clips: np.ndarray) -> tuple[PackedSignatures, np.ndarray]:
        """The packed signatures of `config` for the clips (positions) in `clips` that have it."""
        key = (config, clips.tobytes())
        if key not in self._subsets:
            members = self.members[config]
            sel = np.flatnonzero(np.isin(members, clips))
            self._subsets[key] = (self.packed[config].subset(sel), members[sel])
        return self._subsets[key]

    def calibration(self, config: RetrievalConfig) -> float:
        cal = self.normalization.get("calibration", {}).get(config.name)
        if cal is None or cal.get("factor") is None:
            return 1.0
        return float(cal["factor"])


def query_signature_pair(query_signatures: Mapping[str, Signature | None], cfg: RetrievalConfig):
    """(primary, fallback) signatures of a query under `cfg` (None where absent); ValueError if
    it has neither."""
    q_main = query_signatures.get(cfg.signature)
    q_fb = query_signatures.get(cfg.fallback) if cfg.fallback else None
    q_main = q_main if isinstance(q_main, Signature) else None
    q_fb = q_fb if isinstance(q_fb, Signature) else None
    if q_main is None and q_fb is None:
        raise ValueError(f"the query has neither a {cfg.signature!r} nor a fallback signature")
    return q_main, q_fb

@dataclass(frozen=True, eq=False)
class ScoringGroup:
    """Clips of the index scored alike for one query.

    Args:
      query: the query's signature compared in this group.
      config: the signature configuration compared (a key of `index.packed`).
      kwargs: the keyword arguments of `distance.distances` (weights, window, histogram,
        registration, precision, mirror).
      factor: the calibration factor the distances are multiplied by (1 for the primary group).
      members: `index.members[config]` (index positions of the clips that have `config`).
      rows: the rows of `members` in this group (ascending).
    """

    query: Signature
    config: str
    kwargs: dict
    factor: float
    members: np.ndarray
    rows: np.ndarray

    @property
    def positions(self) -> np.ndarray:
        """Index positions of the group's clips (ascending)."""
        return self.members[self.rows]

    @property
    def whole(self) -> bool:
        """True when the group holds every clip of its configuration."""
        return self.rows.size == self.members.size


def scoring_groups(query_signatures: Mapping[str, Signature | None], index: "RetrievalIndex",
                   config: "str | RetrievalConfig", keep: np.ndarray | None = None) -> list[ScoringGroup]:
    """How the clips of `index` (those allowed by `keep`: bool [n], default all) are scored
    for a query under `config`: the primary group (the clips that have the primary signature,
    when the query has it too) and the fallback group (the other clips that have the fallback
    signature, when the query has that), each with its query signature, distance settings and
    calibration factor. Empty groups are left out; a clip in no group is incomparable (+inf).
    Raises ValueError if the query has neither signature."""
    cfg = resolve_config(config)
    q_main, q_fb = query_signature_pair(query_signatures, cfg)
    groups = []
    if q_main is not None and cfg.signature in index.packed:
        members = index.members[cfg.signature]
        rows = np.arange(members.size) if keep is None else np.flatnonzero(keep[members])
        groups.append(ScoringGroup(q_main, cfg.signature, cfg.primary_kwargs(), 1.0, members, rows))
        need = ~index.has(cfg.signature)
    else:
        need = np.ones(index.n, dtype=bool)
    if q_fb is not None and cfg.fallback in index.packed:
        members = index.members[cfg.fallback]
        allowed = need[members] if keep is None else need[members] & keep[members]
        groups.append(ScoringGroup(q_fb, cfg.fallback, cfg.fallback_kwargs(), index.calibration(cfg), members,
                                   np.flatnonzero(allowed)))
    return [g for g in groups if g.rows.size]


def clip_distances(query_signatures: Mapping[str, Signature | None], index: RetrievalIndex,
                   config: str | RetrievalConfig = "default") -> np.ndarray:
    """D(query, clip) for every clip of the index, float64 [n]; +inf where no signature pair is
    comparable. The primary signature is used wherever both sides have it; the fallback (times
    the calibration factor) for the clips that lack it, or for all clips if the query lacks it
    (`scoring_groups`). Two packed sets and masks, no loop over clips."""
    out = np.full(index.n, np.inf)
    for g in scoring_groups(query_signatures, index, config):
        if g.whole:
            packed, members = index.packed[g.config], g.members
        else:
            packed, members = index.restricted(g.config, g.positions)
        d = distances(g.query, packed, scale=index.scales[g.config], **g.kwargs)
        out[members] = d if g.factor == 1.0 else g.factor * d
    return out


def rank(query_signatures: Mapping[str, Signature | None], index: RetrievalIndex,
         config: str | RetrievalConfig = "default", k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(order, distances): clip positions best first and their distances (distances[r] belongs to
    clip order[r]); all n clips, or the first k. Ties keep index order; +inf (incomparable) last."""
    d = clip_distances(query_signatures, index, config)
    order = ranking_order(d, k)
    return order, d[order]


def pack_rows(rows: Sequence[Mapping], config: str) -> tuple[PackedSignatures | None, np.ndarray]:
    """Signature-table row dicts -> (PackedSignatures of `config`, indices of the rows kept).
    Rows without that configuration are skipped; (None, []) if no row has it."""
    from .rows import signature_from_row

    sigs, kept = [], []
    for i, row in enumerate(rows):
        sig = signature_from_row(row, config)
        if sig is not None:
            sigs.append(sig)
            kept.append(i)
    kept = np.asarray(kept, dtype=np.int64)
    if not sigs:
        return None, kept
    return PackedSignatures.from_signatures(sigs), kept


def jsonable(x):
    """x with numpy values as Python ones and non-finite floats as None (JSON-ready)."""
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return v if np.isfinite(v) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
