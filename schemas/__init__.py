"""mocap_retrieval.schemas: Arrow schemas of every table, and the Beam row types derived from them."""

from .tables import (
    ERROR_SCHEMA,
    RESULT_SCHEMA,
    SIGNATURE_CONFIG_NAMES,
    SIGNATURE_SCHEMA,
    TABLE_FORMAT_VERSION,
    ErrorRow,
    ResultRow,
    SignatureRow,
    beam_row_type,
    schema_with_metadata,
    signature_columns,
)

__all__ = [
    "ERROR_SCHEMA",
    "RESULT_SCHEMA",
    "SIGNATURE_CONFIG_NAMES",
    "SIGNATURE_SCHEMA",
    "TABLE_FORMAT_VERSION",
    "ErrorRow",
    "ResultRow",
    "SignatureRow",
    "beam_row_type",
    "schema_with_metadata",
    "signature_columns",
]
