"""mocap_retrieval.schemas: Arrow schemas of every table, the Beam row types derived from them,
and the one registry of signature configurations (`signatures.py`).

Names load lazily: `schemas.signatures` (pure Python) is imported by the signature core without
pulling in pyarrow, and the registry-derived names (`SIGNATURE_SCHEMA`, `SignatureRow`,
`SIGNATURE_CONFIG_NAMES`) are current when looked up.
"""

from __future__ import annotations

import importlib

_LAZY = {
    "ERROR_SCHEMA": "tables",
    "RESULT_SCHEMA": "tables",
    "SIGNATURE_CONFIG_NAMES": "tables",
    "SIGNATURE_SCHEMA": "tables",
    "TABLE_FORMAT_VERSION": "tables",
    "COARSE_FORMAT_VERSION": "tables",
    "ErrorRow": "tables",
    "ResultRow": "tables",
    "SignatureRow": "tables",
    "beam_row_type": "tables",
    "schema_with_metadata": "tables",
    "signature_columns": "tables",
    "signature_schema": "tables",
    "signature_row_type": "tables",
    "SignatureConfig": "signatures",
    "SIGNATURE_CONFIGS": "signatures",
    "register": "signatures",
    "unregister": "signatures",
    "registered": "signatures",
    "config_names": "signatures",
    "get_config": "signatures",
    "layout_of": "signatures",
    "coarse_bins": "signatures",
}
# Looked up on every access (they follow the registry), never cached in this module's globals.
_LIVE = {"SIGNATURE_CONFIG_NAMES", "SIGNATURE_SCHEMA", "SignatureRow"}

__all__ = sorted(_LAZY)


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    if name not in _LIVE:
        globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))
