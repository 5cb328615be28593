"""Path and query parameters the routes share.

Ids and version numbers are SQLite INTEGERs: a larger number names nothing, and the driver cannot
even pass it to a query (it raised OverflowError, a 500, until schemathesis found it), so it is
refused at the edge with 422 like any other malformed parameter.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import Path, Query

SQLITE_INTEGER_MAX = 2**63 - 1

RowId = Annotated[int, Path(ge=0, le=SQLITE_INTEGER_MAX, description="a session, job or version number")]
VersionQuery = Annotated[int, Query(ge=1, le=SQLITE_INTEGER_MAX, description="a version number")]
