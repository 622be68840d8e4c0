"""The one registry of signature configurations (pure Python: no numpy, no Beam).

A signature configuration is a named way to turn a motion into a signature
(transforms/signature.py computes it from the `SignatureConfig` registered here). Everything else
about it derives from this registry, never from a list spelled out elsewhere:

- the signature table's column group `<name>_rows`, `<name>_features`, `<name>_histogram`,
  `<name>_error` (schemas/tables.py `signature_schema()`, in registration order);
- its layout ("registered": rows in ascending s, compared with registration; "canonical": fixed
  name-ordered pairs) for reading it back (transforms/rows.py, transforms/store.py);
- its coarse-vector segment (`coarse_bins`, transforms/coarse.py `coarse_layout()`);
- which configurations `compute_signatures`, the row codec, the stored index and the queries
  compute and read (`config_names()`).

Adding a configuration is one `register(...)` call (below for the built-in ones); a retrieval
configuration that compares it goes in transforms/retrieval.py (`RETRIEVAL_CONFIGS`).
`registered(config)` adds one for the duration of a `with` block (tests).
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import Iterator, Mapping

__all__ = [
    "SignatureConfig",
    "SIGNATURE_CONFIGS",
    "ROW_REQUIRES_ONE_OF",
    "register",
    "unregister",
    "registered",
    "config_names",
    "get_config",
    "layout_of",
    "coarse_bins",
]

LAYOUTS = ("registered", "canonical")


@dataclass(frozen=True)
class SignatureConfig:
    """How a motion becomes a signature (README, The method 2; transforms/signature.py).

    Args:
      name: the configuration's name (also the prefix of its table columns).
      layout: "registered" (rows by ascending s) or "canonical" (the fixed name-ordered pairs).
      resample_fps: the rate the clip is resampled to; None keeps the clip's own rate.
      smooth_sigma_frames: Gaussian sigma, in frames at the (resampled) rate.
      d_location: "mean": mean(d); "cv": std(d)/mean(d), scale-free.
      weight_floor_m: floor of the MST edge weights, metres.
      histogram_bins: bins of the shape histogram h.
      pair_chunk_elements: frames x pairs per chunk; bounds peak memory.
      body_scale: body-size normalisation of the root-centred positions (speeds, accelerations,
        distances then come in body sizes, not metres): "none"; "limbs": median over frames of
        the summed lengths of the canonical segments (canonical layout only, else as
        "gyration"); "gyration": median over frames of the RMS distance of the points to their
        centroid (needs no joint names).
      points: canonical layout only: the canonical point names kept (None: all 16).
      drop_rigid_pairs: canonical layout only: drop the pairs that are (nearly) rigid on every
        skeleton (bones, shoulder and hip girdles): their distance statistics measure the
        skeleton's definition and the sensor's noise (Kinect bone lengths jitter), not the motion.
    """

    name: str
    layout: str = "registered"
    resample_fps: float | None = None
    smooth_sigma_frames: float = 0.0
    d_location: str = "mean"
    weight_floor_m: float = 1e-4
    histogram_bins: int = 20
    pair_chunk_elements: int = 1_000_000
    body_scale: str = "none"
    points: tuple[str, ...] | None = None
    drop_rigid_pairs: bool = False

    def __post_init__(self):
        if self.layout not in LAYOUTS:
            raise ValueError(f"layout must be 'registered' or 'canonical', not {self.layout!r}")
        if self.d_location not in ("mean", "cv"):
            raise ValueError(f"d_location must be 'mean' or 'cv', not {self.d_location!r}")
        if self.body_scale not in ("none", "limbs", "gyration"):
            raise ValueError(f"body_scale must be 'none', 'limbs' or 'gyration', not {self.body_scale!r}")


# name -> (SignatureConfig, coarse bins); insertion order is the column order of the table.
_REGISTRY: dict[str, tuple[SignatureConfig, int]] = {}


def register(config: SignatureConfig, coarse_bins: int = 16) -> SignatureConfig:
    """Adds a signature configuration (its columns, coarse segment, computation) everywhere.

    Args:
      config: the configuration; its name must be new and a plain identifier (it prefixes columns).
      coarse_bins: bins of its segment of the coarse vector (transforms/coarse.py).
    """
    if not isinstance(config, SignatureConfig):
        raise TypeError(f"register() takes a SignatureConfig, not {type(config).__name__}")
    if not config.name.isidentifier() or config.name == "default":
        raise ValueError(f"signature config name {config.name!r} must be an identifier other than 'default'")
    if config.name in _REGISTRY:
        raise ValueError(f"signature config {config.name!r} is already registered")
    if int(coarse_bins) < 1:
        raise ValueError("coarse_bins must be >= 1")
    _REGISTRY[config.name] = (config, int(coarse_bins))
    return config


def unregister(name: str) -> None:
    """Removes a configuration added by `register` (tests; the built-in ones stay)."""
    if name in _BUILTIN:
        raise ValueError(f"the built-in signature config {name!r} cannot be unregistered")
    _REGISTRY.pop(name, None)


@contextlib.contextmanager
def registered(config: SignatureConfig, coarse_bins: int = 16) -> Iterator[SignatureConfig]:
    """`with registered(SignatureConfig("mine", ...)):` the configuration exists inside the block."""
    register(config, coarse_bins)
    try:
        yield config
    finally:
        unregister(config.name)


def config_names() -> tuple[str, ...]:
    """The registered configurations, in table column order."""
    return tuple(_REGISTRY)


def get_config(name: str) -> SignatureConfig:
    try:
        return _REGISTRY[name][0]
    except KeyError:
        raise ValueError(f"unknown signature config {name!r}; known: {sorted(_REGISTRY)}") from None


def layout_of(name: str) -> str:
    return get_config(name).layout


def coarse_bins(name: str) -> int:
    get_config(name)
    return _REGISTRY[name][1]


class _Configs(Mapping):
    """Read-only live view {name: SignatureConfig} of the registry."""

    def __getitem__(self, name: str) -> SignatureConfig:
        return _REGISTRY[name][0]

    def __iter__(self):
        return iter(list(_REGISTRY))

    def __len__(self) -> int:
        return len(_REGISTRY)

    def __repr__(self) -> str:
        return f"SIGNATURE_CONFIGS({list(_REGISTRY)})"


SIGNATURE_CONFIGS: Mapping[str, SignatureConfig] = _Configs()

# The built-in configurations (transforms/signature.py documents each).
register(SignatureConfig("paper"))
register(SignatureConfig("generic", resample_fps=30.0, smooth_sigma_frames=6.0, d_location="cv"))
register(SignatureConfig("canonical", layout="canonical", resample_fps=30.0, smooth_sigma_frames=6.0, d_location="cv"))
_BUILTIN = frozenset(_REGISTRY)

# A clip is indexed (a signature row) when at least one of these yields a signature: the
# name-free ones, which the default retrieval falls back to; otherwise it is an error row.
ROW_REQUIRES_ONE_OF = ("paper", "generic")
