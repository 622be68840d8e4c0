"""Turning motions and signatures into table rows, and back (Beam-free).

Rows are plain dicts keyed by the columns of `mocap_retrieval.schemas` (what Beam's parquetio
writes and reads). The Beam transforms in `index.py` only move these dicts around.
"""

from __future__ import annotations

import csv
import datetime
import hashlib
import io
import posixpath
from dataclasses import dataclass, field

import numpy as np

from ..schemas.signatures import ROW_REQUIRES_ONE_OF, config_names, layout_of
from ..schemas.tables import signature_schema
from .motion import Motion, MotionError
from .signature import N_FEATURES, SIGNATURE_FORMAT_VERSION, Signature, compute_signatures

__all__ = [
    "Provenance",
    "LabelInfo",
    "parse_labels",
    "lookup_label",
    "clip_id_for",
    "signature_row",
    "error_row",
    "signature_from_row",
    "utc_now",
]


def utc_now() -> datetime.datetime:
    return datetime.datetime.now(datetime.timezone.utc).replace(microsecond=0)


@dataclass(frozen=True)
class Provenance:
    """Where a clip came from; enough to decide on a later run whether it changed."""

    source_path: str
    container_path: str
    container_size: int
    container_mtime: float
    content_hash: str = ""
    container_hash: str | None = None
    dependencies: tuple[str, ...] = field(default_factory=tuple)  # "path|size|mtime"

    def base(self) -> dict:
        return {
            "source_path": self.source_path,
            "container_path": self.container_path,
            "container_size": int(self.container_size),
            "container_mtime": float(self.container_mtime),
            "container_hash": self.container_hash,
        }


@dataclass(frozen=True)
class LabelInfo:
    label: str | None = None
    performer: str | None = None
    dataset: str | None = None


LABELS_MAX_LINE_BYTES = 64 * 2**10  # one labels CSV line
LABELS_MAX_ROWS = 2_000_000


def _label_lines(source, max_line: int):
    """(line number, text) per physical line of a str, bytes or file object (binary or text),
    read in 64 KiB pieces so a line of any length costs at most `max_line` bytes."""
    if isinstance(source, (bytes, bytearray)):
        source = io.BytesIO(bytes(source))
    elif isinstance(source, str):
        source = io.StringIO(source)
    pending, number, first = None, 0, True
    while True:
        piece = source.read(65536)
        if pending is None:
            pending = piece[:0] if piece else ""
        if not piece:
            break
        pending += piece
        *lines, pending = pending.splitlines(keepends=True) if pending else [pending]
        if pending and pending[-1:] in ("\n", b"\n", "\r", b"\r"):
            lines.append(pending)
            pending = pending[:0]
        for line in lines:
            number += 1
            yield number, _decode_label_line(line, number, first, max_line)
            first = False
        if len(pending) > max_line:
            raise ValueError(f"labels CSV line {number + 1} is longer than {max_line} bytes")
    if pending:
        yield number + 1, _decode_label_line(pending, number + 1, first, max_line)


def _decode_label_line(line, number: int, first: bool, max_line: int) -> str:
    if len(line) > max_line:
        raise ValueError(f"labels CSV line {number} is longer than {max_line} bytes")
    if isinstance(line, bytes):
        try:
            line = line.decode("utf-8-sig" if first else "utf-8")
        except UnicodeDecodeError as exc:
            raise ValueError(f"labels CSV line {number} is not UTF-8 ({exc})") from None
    elif first:
        line = line.lstrip("\ufeff")
    return line


def parse_labels(source, ambiguous: list | None = None) -> dict[str, LabelInfo]:
    """Labels CSV (columns path,label[,performer][,source]) -> {file name: LabelInfo}.

    `source`: the text, its bytes, or a file object (read line by line, at most
    LABELS_MAX_LINE_BYTES per line and LABELS_MAX_ROWS rows). A clip matches the row whose file
    name equals the clip's file name (unique in the shared data); a file name that appears twice
    with different labels is ambiguous and dropped. Odd input is a ValueError naming the line,
    never a silent skip: a quoted field that does not end on its line (an unterminated quote
    would swallow the rows after it), a row without a path, more fields than columns.
    `ambiguous`: a list that receives (file name, sorted labels) of each dropped name, so that
    the caller can say so.
    """
    out: dict[str, LabelInfo] = {}
    conflicts: dict[str, set] = {}
    header = None
    for number, line in _label_lines(source, LABELS_MAX_LINE_BYTES):
        if not line.strip():
            continue
        try:
            fields = next(csv.reader([line], strict=True))
        except csv.Error as exc:
            raise ValueError(f"labels CSV line {number}: {exc} (an unterminated or misplaced quote?)") from None
        if header is None:
            header = [h.strip() for h in fields]
            if "path" not in header or "label" not in header:
                raise ValueError("labels CSV needs at least the columns 'path' and 'label'")
            continue
        if len(fields) > len(header):
            raise ValueError(f"labels CSV line {number}: {len(fields)} fields, the header has {len(header)}")
        row = dict(zip(header, fields))
        name = posixpath.basename((row.get("path") or "").strip().replace("\\", "/"))
        if not name:
            raise ValueError(f"labels CSV line {number}: no file name in the 'path' column")
        if len(out) >= LABELS_MAX_ROWS and name not in out:
            raise ValueError(f"labels CSV has more than {LABELS_MAX_ROWS} rows")
        info = LabelInfo(
            label=(row.get("label") or None),
            performer=(row.get("performer") or None),
            dataset=(row.get("source") or None),
        )
        if name in out and out[name] != info:
            conflicts.setdefault(name, {out[name].label}).add(info.label)
        out[name] = info
    if header is None:
        raise ValueError("labels CSV needs at least the columns 'path' and 'label'")
    for name in conflicts:
        del out[name]
    if ambiguous is not None:
        ambiguous.extend((name, sorted(str(v) for v in conflicts[name])) for name in sorted(conflicts))
    return out


def lookup_label(labels: dict[str, LabelInfo] | None, source_path: str) -> LabelInfo:
    if not labels:
        return LabelInfo()
    return labels.get(posixpath.basename(source_path.replace("\\", "/")), LabelInfo())


def content_hash(data: bytes, dependency_bytes: list[bytes] = (), data_hash=None) -> str:
    """data_hash: hashlib.sha256(data) when the caller has it already (not changed here)."""
    h = data_hash.copy() if data_hash is not None else hashlib.sha256(data)
    for dep in dependency_bytes:
        h.update(b"\0dep\0")
        h.update(hashlib.sha256(dep).digest())
    return h.hexdigest()


def clip_id_for(content_hash_hex: str) -> str:
    # Derived from content only: identical bytes give the same id wherever they are stored.
    return "clip-" + content_hash_hex[:24]


def _flat(sig: Signature) -> tuple[int, np.ndarray, np.ndarray]:
    # numpy, not Python lists: Beam pickles an array as one buffer between stages (a list of
    # 10k floats is coded float by float), and pyarrow writes either as list<float32>.
    return sig.rows, np.ascontiguousarray(sig.features, dtype=np.float32).reshape(-1), np.asarray(sig.histogram, dtype=np.float32)


def signature_row(
    motion: Motion,
    provenance: Provenance,
    label: LabelInfo,
    indexed_at: datetime.datetime,
    configs=None,
) -> dict:
    """One signature-table row (a column group per registered configuration,
    schemas/signatures.py; `configs`: the ones computed, None = all); raises MotionError if no
    configuration yields a signature that the default retrieval can use
    (`ROW_REQUIRES_ONE_OF`: paper and generic both fail)."""
    from .canonical import canonical_family

    names = config_names()
    sigs = dict(compute_signatures(motion, names if configs is None else configs))
    for c, sig in list(sigs.items()):  # a NaN/inf signature never gets into a table
        if isinstance(sig, Signature) and not (np.all(np.isfinite(sig.features)) and np.all(np.isfinite(sig.histogram))):
            sigs[c] = MotionError("parse_error", f"{provenance.source_path}: non-finite values in the {c} signature (NaN or inf in the motion)")
    usable = [c for c in ROW_REQUIRES_ONE_OF if c in sigs and not isinstance(sigs[c], MotionError)]
    if not usable:
        first = next(v for v in sigs.values() if isinstance(v, MotionError))
        raise first
    fam = canonical_family(motion.joint_names)
    row = provenance.base()
    row.update(
        clip_id=clip_id_for(provenance.content_hash),
        content_hash=provenance.content_hash,
        dependencies=list(provenance.dependencies),
        format=motion.format,
        joint_count=motion.joint_count,
        joint_names=list(motion.joint_names),
        root_joint=(motion.joint_names[motion.root] if motion.root is not None else None),
        frame_count=motion.frame_count,
        fps=float(motion.fps),
        duration_s=float(motion.duration_s),
        unit_scale=float(motion.unit_scale),
        reader_notes=list(motion.notes),
        label=label.label,
        performer=label.performer,
        dataset=label.dataset,
        canonical_family=fam[0] if fam else None,
        signature_version=SIGNATURE_FORMAT_VERSION,
        time_indexed=indexed_at,
        index_options=None,  # set by the index transforms (index_options())
    )
    for c in names:
        sig = sigs.get(c)
        if isinstance(sig, Signature):
            rows, feats, hist = _flat(sig)
            row.update({f"{c}_rows": rows, f"{c}_features": feats, f"{c}_histogram": hist, f"{c}_error": None})
        else:
            err = f"{sig.kind}: {sig.message}" if isinstance(sig, MotionError) else "not computed"
            row.update({f"{c}_rows": None, f"{c}_features": None, f"{c}_histogram": None, f"{c}_error": err})
    from .coarse import coarse_vector

    row["coarse_vector"] = coarse_vector({c: s for c, s in sigs.items() if c in names})
    return row


def row_is_finite(row: dict) -> bool:
    """False when a stored signature row holds NaN or inf features (an older table's row)."""
    for c in config_names():
        for col in (f"{c}_features", f"{c}_histogram"):
            v = row.get(col)
            if v is not None and len(v) and not np.all(np.isfinite(np.asarray(v, dtype=np.float64))):
                return False
    return True


def index_options(reader_options: dict | None, limits=None) -> str:
    """The options that shaped a row (reader options, input limits), as canonical JSON: stored
    in `index_options`, compared by `--incremental`."""
    import dataclasses
    import json

    given = {"bvh_units": "auto", **(reader_options or {})}  # the readers' default, spelled out or not
    opts = {"reader_options": {k: v for k, v in sorted(given.items()) if v is not None}}
    if limits is not None:
        opts["limits"] = dataclasses.asdict(limits)
    return json.dumps(opts, sort_keys=True, separators=(",", ":"))


def error_row(provenance: Provenance, stage: str, exc: MotionError, indexed_at: datetime.datetime) -> dict:
    row = provenance.base()
    row.update(
        stage=stage,
        error_kind=exc.kind,
        message=exc.message,
        signature_version=SIGNATURE_FORMAT_VERSION,
        time_indexed=indexed_at,
        index_options=None,
    )
    return row


def signature_from_row(row: dict, config: str) -> Signature | None:
    """The stored signature of one configuration, or None if the row has none."""
    rows = row.get(f"{config}_rows")
    if rows is None:
        return None
    feats = np.asarray(row[f"{config}_features"], dtype=np.float32).reshape(int(rows), N_FEATURES)
    hist = np.asarray(row[f"{config}_histogram"], dtype=np.float32)
    layout = layout_of(config)
    return Signature(
        features=feats, histogram=hist, pairs=np.zeros((int(rows), 2), np.int32), point_names=(),
        config=config, layout=layout, version=row.get("signature_version", SIGNATURE_FORMAT_VERSION),
    )


def check_row(row: dict, schema=None) -> None:
    """Raises if a row does not have exactly the schema's columns (default: the signature
    table's; used by tests)."""
    schema = signature_schema() if schema is None else schema
    missing = set(schema.names) - set(row)
    extra = set(row) - set(schema.names)
    if missing or extra:
        raise ValueError(f"row columns differ from schema: missing {sorted(missing)}, extra {sorted(extra)}")
